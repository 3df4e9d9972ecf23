"""DGML as a tracking measurement source, reusing the paper experiments' predictions.

The tracking comparison runs DGML on the same sequences and corruptions as Table I, so the
predictor is memoised (:class:`CachedPredictor`, keyed by sequence name and corruption labels:
corruptions are seeded, so equal keys mean equal inputs) and each DGML forward pass happens once.

Measurements are per step, ``t-1 -> t``: mean ``inv(c_{t-1}) c_t`` of the predicted changes,
covariance from the gate (:class:`fusion.gate_covariance.GateCovarianceModel`, span 1). The gate
model comes from the checkpoint (payload field ``gate_covariance``, or ``gate_covariance.json``
beside it); without one it is fitted on the dataset's ``train`` split (never on evaluation
sequences); without that, a constant model from the caller, and the report says so.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import numpy as np

from eval.experiments.base import Prediction, Predictor
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.gate_covariance import GateCovarianceModel
from fusion.types import Measurement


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


def gate_model_from_checkpoint(path: Path | str) -> GateCovarianceModel | None:
    """The gate covariance model stored with a checkpoint, or None."""
    path = Path(path)
    side = path.parent / "gate_covariance.json"
    if side.is_file():
        return GateCovarianceModel.from_dict(json.loads(side.read_text()))
    from dgml.checkpoint import load_checkpoint

    d = load_checkpoint(path).get("gate_covariance")
    return GateCovarianceModel.from_dict(d) if isinstance(d, dict) else None


def step_residuals(pred: Prediction, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step relative-change residuals (T-1, 3) (measured - true) and alpha (T-1,)."""
    meas = se2.between(pred.changes[:-1], pred.changes[1:])
    true = se2.between(truth[:-1], truth[1:])
    res = meas - true
    res[:, 2] = se2.wrap_angle(res[:, 2])
    alpha = np.full(len(res), 0.5) if pred.alpha is None else np.asarray(pred.alpha[1:], np.float64)
    return res, alpha


def fit_gate_model(predictor: Predictor, dataset: Dataset, names: Iterable[str]) -> GateCovarianceModel:
    """Fit the gate covariance model on the per-step residuals of the named (non-evaluation) sequences."""
    res, alpha = [], []
    for name in names:
        seq = dataset.load(name)
        r, a = step_residuals(predictor(sequence=seq), np.asarray(seq.ground_truth, np.float64))
        res.append(r)
        alpha.append(a)
    res_all, a_all = np.concatenate(res), np.concatenate(alpha)
    return GateCovarianceModel.fit(alpha=np.clip(a_all, 1e-6, 1 - 1e-6), residuals=res_all,
                                   spans=np.ones(len(a_all)))


def measurements(pred: Prediction, stamps: np.ndarray, model: GateCovarianceModel,
                 source: str = "dgml") -> list[Measurement]:
    """Per-step Measurements ``t-1 -> t`` from a prediction, covariance from the gate."""
    n = len(pred.changes)
    if n < 2:
        return []
    means = se2.between(pred.changes[:-1], pred.changes[1:])
    alpha = np.full(n, 0.5) if pred.alpha is None else np.asarray(pred.alpha, np.float64)
    beta = 1.0 - alpha if pred.beta is None else np.asarray(pred.beta, np.float64)
    ok = np.isfinite(alpha[1:]) & np.isfinite(beta[1:])
    a, b = np.where(ok, alpha[1:], 0.5), np.where(ok, beta[1:], 0.5)
    covs = model.covariances(alpha=np.clip(a, 1e-6, 1 - 1e-6), beta=np.clip(b, 1e-6, None),
                             spans=np.ones(n - 1))
    out = []
    for t in range(1, n):
        if not np.all(np.isfinite(means[t - 1])):
            continue  # a non-finite network output says nothing; the tracker sees a missing step
        extras = {"alpha": float(alpha[t]), "beta": float(beta[t])}
        out.append(Measurement(means[t - 1], covs[t - 1], t - 1, t, float(stamps[t - 1]),
                               float(stamps[t]), source, extras))
    return out


def prediction_source(predictor: Predictor, model: GateCovarianceModel, source: str = "dgml"):
    """A tracking ``Source`` over a (cached) predictor."""
    return lambda seq: measurements(predictor(sequence=seq), np.asarray(seq.stamps), model, source)
