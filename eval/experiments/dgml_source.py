"""The memoised DGML predictor shared by the paper experiments and the tracking comparison.

The tracking comparison runs DGML on the same sequences and corruptions as Table I, so the
predictor is memoised (:class:`CachedPredictor`, keyed by sequence name and corruption labels:
corruptions are seeded, so equal keys mean equal inputs) and each DGML forward pass happens once.
DGML as a tracking measurement source is the run-time estimator
(:func:`eval.experiments.components.dgml_source`), as ``inhand track`` runs it.
"""

from __future__ import annotations

from eval.experiments.base import Prediction, Predictor
from eval.sequence import Sequence


class CachedPredictor:
    """Memoises ``predictor(sequence=...)`` by ``(name, meta["corruption"])``."""

    def __init__(self, predictor: Predictor):
        self.predictor = predictor
        self.inputs = getattr(predictor, "inputs", None)
        if hasattr(predictor, "prepare"):
            self.prepare = predictor.prepare
        self._memo: dict[tuple, Prediction] = {}

    def __call__(self, *, sequence: Sequence) -> Prediction:
        key = (sequence.name, tuple(sequence.meta.get("corruption", ())))
        if key not in self._memo:
            self._memo[key] = self.predictor(sequence=sequence)
        return self._memo[key]
