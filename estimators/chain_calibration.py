"""Chained (grasp-span) calibration: how a source's errors add up along its own chain.

Per-measurement calibration (:mod:`estimators.calibration`) makes each measurement honest on
its own span, yet a tracker chains them, and on the simulator their errors are not independent:
tactile slip's per-step errors have a lag-1 autocorrelation of 0.3-0.9 and a per-grasp mean of
up to 1.3 claimed sigma (docs/robustness.md, section 4), so the motion since contact was
over-confident about 5x. Model, per source and axis: the chain's ``j``-th hop (``j = 0, 1, ...``
counts the anchor changes of the source: every step for a step-to-step tracker, every keyframe
for a keyframe one, every window for DGML) has its variance scaled by

    f(j) = a + 2 b j          (a >= 1: short-range correlation; b >= 0: a per-grasp bias)

so that a chain of ``n`` hops of variance ``c`` claims ``sum_j f(j) c = n c (a + b (n - 1))``,
the variance growth ``n s^2 + n^2 b'^2`` of white noise plus a constant bias: a Markov chain
of independent factors that still has the right marginal variance at every length. Sources
reading the same input (tactile slip and ICP see the same gel image) are also correlated with
each other: ``rho`` is the correlation of their chained errors, and a tracker that fuses ``k`` of
them over one step scales each by ``1 + rho (k - 1)`` (:func:`fusion.consistency.chain_scaled`).
Fitted on chained residuals of held-out grasps (train split for the classical estimators), never
on the evaluation grasps; the terms travel in ``Measurement.extras`` (:data:`EXTRA_KEYS`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from estimators.errors import EstimatorError
from fusion import se2
from fusion.consistency import CHAIN_A, CHAIN_B, SHARED_RHO, informative
from fusion.types import Measurement

#: a-grid (log-spaced 1..200) and b-grid (0 and log-spaced 1e-4..10) searched per axis
A_GRID = np.geomspace(1.0, 200.0, 61)
B_GRID = np.concatenate([[0.0], np.geomspace(1e-4, 10.0, 81)])
EXTRA_KEYS = CHAIN_A + CHAIN_B + (SHARED_RHO,)
#: share of chained errors inside their 95 % interval on the fit split: a margin for unknown
#: objects, 0.99 chosen by a split-half check (held-out coverage 0.984 / 0.892 at 0.99 against
#: 0.972 / 0.880 at 0.97, docs/robustness.md); the shipped sim.json was fitted with it. The
#: chi-square(1) 95 % quantile
COVERAGE_TARGET, CHI2_1_95 = 0.99, 3.841458820694124


@dataclass(frozen=True)
class ChainTerm:
    """One source's chained-error model: ``a``, ``b`` (3,) per axis (x, y, theta), ``rho`` the
    correlation with the other sources of its input group."""

    a: tuple[float, float, float] = (1.0, 1.0, 1.0)
    b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rho: float = 0.0

    def __post_init__(self) -> None:
        a, b = tuple(float(v) for v in self.a), tuple(float(v) for v in self.b)
        if len(a) != 3 or len(b) != 3 or min(a) < 1.0 or min(b) < 0.0 or not 0 <= self.rho <= 1:
            raise EstimatorError(f"ChainTerm: expected a (3,) >= 1, b (3,) >= 0 and rho in [0, 1], "
                                 f"got a={self.a}, b={self.b}, rho={self.rho}")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "rho", float(self.rho))

    def extras(self) -> dict[str, float]:
        return {**dict(zip(CHAIN_A, self.a)), **dict(zip(CHAIN_B, self.b)), SHARED_RHO: self.rho}

    def to_dict(self) -> dict:
        return {"a": list(self.a), "b": list(self.b), "rho": self.rho}

    @classmethod
    def from_dict(cls, d: Mapping) -> "ChainTerm":
        unknown = sorted(set(d) - {"a", "b", "rho"})
        if unknown:
            raise EstimatorError(f"ChainTerm: unknown field(s) {unknown} (expected a, b, rho)")
        return cls(a=tuple(d.get("a", (1.0,) * 3)), b=tuple(d.get("b", (0.0,) * 3)),
                   rho=float(d.get("rho", 0.0)))


def with_chain(meas: Measurement, term: ChainTerm | None) -> Measurement:
    """``meas`` carrying ``term`` in its extras (unchanged when ``term`` is None)."""
    if term is None:
        return meas
    return dataclasses.replace(meas, extras={**meas.extras, **term.extras()})


@dataclass(frozen=True)
class ChainRows:
    """One source's chains on some grasps: per chain prefix (one row per measurement) the
    chained error ``e`` (N, 3), and the per-hop variances ``c`` with their hop index ``j``,
    stored as the prefix sums ``s0 = sum c`` and ``s1 = sum j c`` (N, 3), the grasp id and the
    prefix's end step (N,)."""

    e: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    grasp: np.ndarray
    i1: np.ndarray

    def claimed(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N, 3) chained variance under per-axis ``a``, ``b``: ``sum_j (a + 2 b j) c_j``."""
        return a * self.s0 + 2.0 * b * self.s1


def chain_rows(measurements: Sequence[Measurement], truth: np.ndarray, grasp: int = 0) -> ChainRows:
    """Chain prefixes of one source on one grasp. ``truth``: (T, 3) true in-hand motion since
    contact (mm, mm, rad). Informative measurements only, sorted by end step; a hop closes when
    the anchor moves to the previous measurement's end (else the chain restarts there)."""
    ms = sorted((m for m in measurements if informative(m)), key=lambda m: (m.i1, m.i0))
    rows_e, rows_0, rows_1 = [], [], []
    closed_e, closed_0, closed_1 = np.zeros(3), np.zeros(3), np.zeros(3)
    anchor, hop, last = None, 0, None
    for m in ms:
        if anchor is not None and m.i0 != anchor:
            if last is not None and m.i0 == last.i1:      # the previous segment is closed
                e_last, c_last = _err(last, truth), np.diag(last.covariance)
                closed_e, closed_0 = closed_e + e_last, closed_0 + c_last
                closed_1 = closed_1 + hop * c_last
                hop += 1
            else:                                         # a gap: the chain restarts
                closed_e, closed_0, closed_1, hop = np.zeros(3), np.zeros(3), np.zeros(3), 0
        anchor, last = m.i0, m
        c = np.diag(m.covariance)
        rows_e.append(closed_e + _err(m, truth))
        rows_0.append(closed_0 + c)
        rows_1.append(closed_1 + hop * c)
    n = len(rows_e)
    return ChainRows(np.reshape(rows_e, (n, 3)), np.reshape(rows_0, (n, 3)),
                     np.reshape(rows_1, (n, 3)), np.full(n, grasp),
                     np.array([m.i1 for m in ms], int))


def _err(m: Measurement, truth: np.ndarray) -> np.ndarray:
    return se2.log(se2.between(se2.between(truth[m.i0], truth[m.i1]), m.mean))


def stack(rows: Iterable[ChainRows]) -> ChainRows:
    rows = [r for r in rows if len(r.e)]
    if not rows:
        return ChainRows(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int),
                         np.zeros(0, int))
    return ChainRows(*(np.concatenate([getattr(r, f) for r in rows])
                       for f in ("e", "s0", "s1", "grasp", "i1")))


def fit_axis(rows: ChainRows, axis: int, *, target: float = COVERAGE_TARGET) -> tuple[float, float]:
    """``(a, b)`` of one axis: the least inflation (smallest mean log claimed variance) for
    which, each grasp weighing the same, a share ``target`` of the chained errors lies inside
    their 95 % interval (``e^2 / claimed <= 3.84``) over the first and over the second half of
    every chain (two conditions for two parameters: the level and the growth; grid search).
    Coverage rather than the mean: the chained errors are heavy-tailed across grasps (a few
    biased grasps), and a coverage target with a margin (:data:`COVERAGE_TARGET`) carries better
    to unknown objects."""
    e2 = rows.e[:, axis] ** 2
    s0, s1 = rows.s0[:, axis], rows.s1[:, axis]
    w, late = _weights(rows.grasp), _late(rows.grasp)
    best, best_cost, fallback = None, np.inf, (float(A_GRID[-1]), float(B_GRID[-1]))
    for a in A_GRID:
        for b in B_GRID:
            claimed = np.maximum(a * s0 + 2 * b * s1, 1e-300)
            inside = (e2 / claimed) <= CHI2_1_95
            early_cov = np.sum(w * inside * ~late) / max(np.sum(w * ~late), 1e-300)
            late_cov = np.sum(w * inside * late) / max(np.sum(w * late), 1e-300)
            if min(early_cov, late_cov) < target:
                continue
            cost = float(np.mean(np.log(claimed)))
            if cost < best_cost:
                best, best_cost = (float(a), float(b)), cost
    return fallback if best is None else best


def _weights(grasp: np.ndarray) -> np.ndarray:
    _, inv, counts = np.unique(grasp, return_inverse=True, return_counts=True)
    return 1.0 / counts[inv]


def _late(grasp: np.ndarray) -> np.ndarray:
    """True on the second half of each grasp's rows."""
    out = np.zeros(len(grasp), bool)
    for g in np.unique(grasp):
        idx = np.flatnonzero(grasp == g)
        out[idx[len(idx) // 2:]] = True
    return out


def fit_chain(rows: ChainRows, *, target: float = COVERAGE_TARGET) -> ChainTerm:
    """The :class:`ChainTerm` (``rho`` 0) of one source's chained residuals (``target``: see
    :func:`fit_axis`)."""
    if len(np.unique(rows.grasp)) < 2:
        raise EstimatorError(f"fit_chain: chained residuals of at least 2 grasps needed, got "
                             f"{len(np.unique(rows.grasp))}")
    (ax, bx), (ay, by), (at, bt) = (fit_axis(rows, k, target=target) for k in range(3))
    return ChainTerm(a=(ax, ay, at), b=(bx, by, bt))


def shared_rho(a: ChainRows, b: ChainRows, term_a: ChainTerm, term_b: ChainTerm) -> float:
    """Correlation (clipped to [0, 1]) of two sources' normalised chained errors at the steps
    both reach, pooled over axes and grasps: the share of their errors they have in common."""
    za = a.e / np.sqrt(a.claimed(np.asarray(term_a.a), np.asarray(term_a.b)))
    zb = b.e / np.sqrt(b.claimed(np.asarray(term_b.a), np.asarray(term_b.b)))
    where = {(int(g), int(i)): k for k, (g, i) in enumerate(zip(b.grasp, b.i1))}
    pairs = [(k, where[(int(g), int(i))]) for k, (g, i) in enumerate(zip(a.grasp, a.i1))
             if (int(g), int(i)) in where]
    if not pairs:
        return 0.0
    ia, ib = np.array(pairs).T
    x, y = za[ia].ravel(), zb[ib].ravel()
    r = float(np.sum(x * y) / np.sqrt(max(np.sum(x * x) * np.sum(y * y), 1e-300)))
    return float(np.clip(r, 0.0, 1.0))

