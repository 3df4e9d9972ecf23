"""What every experiment shares: per-step predictions, predictors, and the evaluation loop.

A *predictor* is any callable ``predictor(*, sequence) -> Prediction`` that reads a (possibly
corrupted) :class:`~eval.sequence.Sequence` and returns, for every step, the pose change since
step 0 and the gate values. Optional attributes: ``inputs`` (the modalities it reads, so it is
not re-run for corruptions of the others) and ``prepare(seq) -> Sequence`` (its own input
conversion, e.g. a resize; corruptions are then applied to the prepared frames). DGML checkpoints (:mod:`eval.experiments.dgml_predictor`) and any
streaming :class:`fusion.protocols.Estimator` (:func:`predictor_from_estimator`) become
predictors, so the paper's tables run on anything.

:func:`run_conditions` loads each evaluation sequence **once**, applies each condition's
corruptions to it (seeded, in memory, never stored), and runs every predictor on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, Protocol

import numpy as np

from eval.corruptions import CorruptionSpec, corrupt_sequence
from eval.errors import EvalError
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.protocols import Estimator, Frame


@dataclass(frozen=True)
class Prediction:
    """Per-step output of a predictor on one sequence.

    changes: (T, 3) float64 pose change since step 0, mm/mm/rad (the paper's dp'(t)).
    alpha, beta: (T,) float64 gate values (image, tactile) or None when the model has no gate.
    """

    changes: np.ndarray
    alpha: np.ndarray | None = None
    beta: np.ndarray | None = None


class Predictor(Protocol):
    def __call__(self, *, sequence: Sequence) -> Prediction: ...


@dataclass(frozen=True)
class SeqResult:
    """One predictor on one sequence under one condition, with the ground truth beside it."""

    name: str
    object: str
    known: bool
    truth: np.ndarray
    prediction: Prediction
    surface: str | None = None  # tactile surface kind (simulator: meta["generator"]["surface"])


def frames_of(seq: Sequence) -> Iterable[Frame]:
    """The sequence as a stream of :class:`Frame` (camera / tactile None when absent)."""
    for t in range(seq.length):
        yield Frame(index=t, stamp=float(seq.stamps[t]),
                    camera=None if seq.camera is None else seq.camera[t],
                    tactile=None if seq.tactile is None else seq.tactile[t])


def chain_measurements(length: int, measurements: Iterable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chain ``Measurement`` spans into (T, 3) changes since step 0, plus alpha, beta (T,).

    A measurement ``i0 -> i1`` sets ``pose[i1] = pose[i0] * mean``; a step without one keeps
    the previous pose (zero-motion fallback). Gate values come from ``extras`` (NaN if absent).
    """
    poses = np.zeros((length, 3))
    alpha, beta = np.full(length, np.nan), np.full(length, np.nan)
    have = np.zeros(length, bool)
    have[0] = True
    by_end = {m.i1: m for m in measurements if m is not None}
    for t in range(1, length):
        m = by_end.get(t)
        if m is not None and 0 <= m.i0 < t and have[m.i0]:
            poses[t] = se2.compose(poses[m.i0], m.mean)
            alpha[t] = m.extras.get("alpha", np.nan)
            beta[t] = m.extras.get("beta", np.nan)
        else:
            poses[t] = poses[t - 1]
        have[t] = True
    return poses, alpha, beta


def run_estimator(estimator: Estimator, seq: Sequence) -> list:
    """Stream ``seq`` through ``estimator``; the list of Measurements it returned (None dropped)."""
    frames = iter(frames_of(seq))
    estimator.reset(first_frame=next(frames))
    return [m for m in (estimator.update(frame=f) for f in frames) if m is not None]


def predictor_from_estimator(make: Callable[[Sequence], Estimator]) -> Predictor:
    """A predictor that builds an estimator per sequence (``make(seq)``) and chains its output."""

    def predict(*, sequence: Sequence) -> Prediction:
        poses, alpha, beta = chain_measurements(sequence.length, run_estimator(make(sequence), sequence))
        has_gate = bool(np.isfinite(alpha).any())
        return Prediction(poses, alpha if has_gate else None, beta if has_gate else None)

    return predict


def eval_groups(dataset: Dataset, splits: Mapping[str, str] | None = None) -> dict[str, list[str]]:
    """Sequence names per group ``known`` / ``unknown``.

    Uses the manifest splits ``eval_known`` / ``eval_unknown`` when present, else the ``eval``
    split divided by ``meta["known"]``. Raises :class:`EvalError` naming what is missing.
    """
    have = dataset.manifest.get("splits", {})
    splits = dict(splits or {"known": "eval_known", "unknown": "eval_unknown"})
    if all(s in have for s in splits.values()):
        return {g: dataset.split(s) for g, s in splits.items()}
    if "eval" in have:
        names = dataset.split("eval")
        return {"known": [n for n in names if dataset.meta(n).get("known", True)],
                "unknown": [n for n in names if not dataset.meta(n).get("known", True)]}
    raise EvalError(f"{dataset.root}/manifest.json: field 'splits' needs {sorted(splits.values())} "
                    f"or 'eval' (has {sorted(have)})")


def _check(pred: Prediction, seq: Sequence, who: str) -> Prediction:
    changes = np.asarray(pred.changes, dtype=np.float64)
    if changes.shape != (seq.length, 3):
        raise EvalError(f"predictor {who!r} on {seq.name}: changes shape {changes.shape}, "
                        f"expected ({seq.length}, 3)")
    return pred


def _surface(seq: Sequence) -> str | None:
    gen = seq.meta.get("generator")
    surface = gen.get("surface") if isinstance(gen, dict) else None
    return str(seq.meta.get("surface", surface)) if (surface or "surface" in seq.meta) else None


def run_conditions(dataset: Dataset, names: Iterable[str], predictors: Mapping[str, Predictor],
                   conditions: Mapping[str, tuple[CorruptionSpec, ...]], *, seed: int = 0,
                   progress: Callable[[Iterable], Iterable] | None = None
                   ) -> dict[tuple[str, str], list[SeqResult]]:
    """Run every predictor on every named sequence under every condition.

    Returns ``{(predictor name, condition name): [SeqResult, ...]}``. Sequences without
    ground truth raise :class:`EvalError`.
    """
    out: dict[tuple[str, str], list[SeqResult]] = {(p, c): [] for p in predictors for c in conditions}
    names = list(names)
    for name in (progress(names) if progress else names):
        seq = dataset.load(name)
        if seq.ground_truth is None:
            raise EvalError(f"{dataset.root}: sequence {name!r} has no ground_truth to evaluate against")
        cache: dict[tuple, Prediction] = {}
        prepared = {p: pr.prepare(seq) if hasattr(pr, "prepare") else seq for p, pr in predictors.items()}
        for cond, specs in conditions.items():
            for pname, predictor in predictors.items():
                # a predictor that declares ``inputs`` is not re-run for corruptions it cannot see
                inputs = getattr(predictor, "inputs", None)
                seen = tuple(s.label() for s in specs if inputs is None or s.modality in inputs)
                if (pname, seen) not in cache:
                    corrupted = corrupt_sequence(prepared[pname], specs, seed=seed)
                    cache[(pname, seen)] = _check(predictor(sequence=corrupted), seq, pname)
                pred = cache[(pname, seen)]
                out[(pname, cond)].append(SeqResult(name, str(seq.meta.get("object", name)),
                                                    bool(seq.meta.get("known", True)),
                                                    np.asarray(seq.ground_truth, np.float64), pred,
                                                    _surface(seq)))
    return out
