"""Chained (grasp-span) calibration: how a source's errors add up along its own chain.

Per-measurement calibration (:mod:`estimators.calibration`) makes each measurement honest on
its own span, yet a tracker chains them, and on the simulator their errors are not independent:
tactile slip's per-step errors have a lag-1 autocorrelation of 0.3-0.9 and a per-grasp mean of
up to 1.3 claimed sigma (docs/robustness.md, section 4), so the motion since contact was
over-confident about 5x. Model, per source and axis: the chain's ``j``-th hop (``j = 0, 1, ...``
counts the anchor changes of the source: every step for a step-to-step tracker, every keyframe
for a keyframe one, every window for DGML) has its variance scaled by

    f(j) = a + 2 b g_L(j),    g_L(j) = L (1 - exp(-j / L))

(``a >= 1``: short-range correlation; ``b > 0``: a bias; ``L``: the bias's persistence in
hops, its correlation decaying as ``exp(-k / L)``; ``L = inf`` gives ``g = j``, a bias constant
over the grasp; ``b < 0`` with a finite ``L``: errors that cancel along the chain, as a scale
error does when a back-and-forth motion returns, the late hops' factor ``a + 2 b L`` below 1).
With ``L = inf`` a chain of ``n`` hops of variance ``c`` claims ``sum_j f(j) c = n c (a + b (n -
1))``, the growth ``n s^2 + n^2 b'^2`` of white noise plus a constant bias; with a finite ``L``
the growth turns linear (slope ``a + 2 b L``) after about ``L`` hops: a bias that is constant
within a 150-step grasp need not stay so over a 3000-step one (docs/robustness.md, "Chained
terms over long grasps"). A Markov chain of independent factors that still has the right
marginal variance at every length. Sources reading the same input (tactile slip and ICP see
the same gel image) are also correlated with each other: ``rho`` is the correlation of their
chained errors, and a tracker that fuses ``k`` of them over one step scales each by
``1 + rho (k - 1)`` (:func:`fusion.consistency.chain_scaled`).
Fitted on chained residuals of held-out grasps of known objects, short and long (:func:`fit_axis`),
never on the evaluation grasps; the terms travel in ``Measurement.extras`` (:data:`EXTRA_KEYS`;
``L`` only where finite, so files and extras written before it mean ``L = inf``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from estimators.errors import EstimatorError
from fusion import se2
from fusion.consistency import (CHAIN_A, CHAIN_B, CHAIN_FLOOR, CHAIN_L, MOTION_K, MOTION_S2, SCALE_SIGMA,
                               SHARED_RHO, informative, measurement_error, persistence, scale_covariance,
                               scale_variance, true_motion)
from fusion.types import Measurement

#: a-grid (log-spaced 1..200), b-grid (0, log-spaced 1e-4..10, and negative, log-spaced
#: -1e-3..-10: errors that cancel along the chain) and L-grid (hops, log-spaced 2..4096 and
#: inf: a constant bias) searched per axis
A_GRID = np.geomspace(1.0, 200.0, 61)
B_GRID = np.concatenate([[0.0], np.geomspace(1e-4, 10.0, 81), -np.geomspace(1e-3, 10.0, 41)])
L_GRID = np.concatenate([np.geomspace(2.0, 4096.0, 12), [np.inf]])
EXTRA_KEYS = CHAIN_A + CHAIN_B + CHAIN_L + (SHARED_RHO, SCALE_SIGMA) + MOTION_S2 + MOTION_K
#: a scale error is fitted from measurements spanning at least SCALE_MIN_MM of true motion, on
#: grasps with at least SCALE_MIN_MEASUREMENTS of them, and only from SCALE_MIN_GRASPS grasps up
SCALE_MIN_MM, SCALE_MIN_MEASUREMENTS, SCALE_MIN_GRASPS = 2.0, 5, 5
#: share of chained errors inside their 95 % interval on the fit split: a margin for unknown
#: objects, 0.99 chosen by a split-half check (held-out coverage 0.984 / 0.892 at 0.99 against
#: 0.972 / 0.880 at 0.97, docs/robustness.md); the shipped sim.json was fitted with it. The
#: chi-square(1) 95 % quantile
COVERAGE_TARGET, CHI2_1_95 = 0.99, 3.841458820694124
#: share of grasps (per hop bin, rounded down) whose coverage is left out of the target: the
#: worst grasps are trimmed so that one grasp unlike the rest (optical flow with 8-9 inliers on
#: one known grasp drove its x term to 37 at 99 % with every grasp counted) does not set a term
TRIM = 0.05
#: hop bins (left edges) in which the coverage target must hold each: the level, the growth and
#: the persistence are set at different chain lengths; a bin with fewer than MIN_BIN_GRASPS
#: grasps joins the one before it
HOP_EDGES, MIN_BIN_GRASPS = (0, 4, 16, 64, 256, 1024), 3


@dataclass(frozen=True)
class ChainTerm:
    """One source's chained-error model: ``a``, ``b``, ``length`` (``L``, hops; inf: a bias
    constant over the grasp) (3,) per axis (x, y, theta), ``rho`` the correlation with the other
    sources of its input group, ``scale`` the 1-sigma share of its translations it misreads
    over a grasp (one factor for every hop, :func:`fit_scale`; 0: none); ``motion_s2``,
    ``motion_k`` (3,) a learned source's motion term (:mod:`estimators.motion_term`; k 0: none),
    applied by the tracker before the chain factor."""

    a: tuple[float, float, float] = (1.0, 1.0, 1.0)
    b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rho: float = 0.0
    length: tuple[float, float, float] = (np.inf, np.inf, np.inf)
    scale: float = 0.0
    motion_s2: tuple[float, float, float] = (1.0, 1.0, 1.0)
    motion_k: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        a, b = tuple(float(v) for v in self.a), tuple(float(v) for v in self.b)
        n = tuple(float(v) for v in self.length)
        cancel_ok = all(bk >= 0.0 or (np.isfinite(nk) and ak + 2 * bk * nk > 0.0)
                        for ak, bk, nk in zip(a, b, n))
        if (len(a) != 3 or len(b) != 3 or len(n) != 3 or min(a) < 1.0 or not cancel_ok
                or not min(n) > 0.0 or not 0 <= self.rho <= 1 or not 0 <= self.scale < 1):
            raise EstimatorError(f"ChainTerm: expected a (3,) >= 1, b (3,) (b < 0 only with a "
                                 f"finite length and a + 2 b length > 0), length (3,) > 0, "
                                 f"rho in [0, 1] and scale in [0, 1), got a={self.a}, b={self.b}, "
                                 f"length={self.length}, rho={self.rho}, scale={self.scale}")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "length", n)
        object.__setattr__(self, "rho", float(self.rho))
        object.__setattr__(self, "scale", float(self.scale))
        try:
            s2, k = _three(self.motion_s2), _three(self.motion_k)
        except (TypeError, ValueError):
            s2 = k = (float("nan"),) * 3
        if not (min(s2) > 0.0 and min(k) >= 0.0 and np.all(np.isfinite(s2 + k))):
            raise EstimatorError(f"ChainTerm: expected motion_s2 (3,) > 0 and motion_k (3,) >= 0, "
                                 f"got {self.motion_s2}, {self.motion_k}")
        object.__setattr__(self, "motion_s2", s2)
        object.__setattr__(self, "motion_k", k)

    @property
    def has_motion(self) -> bool:
        return max(self.motion_k) > 0.0

    def extras(self) -> dict[str, float]:
        finite = {k: v for k, v in zip(CHAIN_L, self.length) if np.isfinite(v)}
        scale = {SCALE_SIGMA: self.scale} if self.scale > 0 else {}
        motion = {**dict(zip(MOTION_S2, self.motion_s2)), **dict(zip(MOTION_K, self.motion_k))} \
            if self.has_motion else {}
        return {**dict(zip(CHAIN_A, self.a)), **dict(zip(CHAIN_B, self.b)), **finite,
                SHARED_RHO: self.rho, **scale, **motion}

    def to_dict(self) -> dict:
        """JSON form; ``length`` only when an axis is finite (null = inf), so a term without a
        persistence writes what files before it held; ``scale`` likewise only when > 0."""
        out = {"a": list(self.a), "b": list(self.b), "rho": self.rho}
        if self.scale > 0:
            out["scale"] = self.scale
        if any(np.isfinite(self.length)):
            out["length"] = [v if np.isfinite(v) else None for v in self.length]
        if self.has_motion:
            out["motion"] = {"s2": list(self.motion_s2), "k": list(self.motion_k)}
        return out

    @classmethod
    def from_dict(cls, d: Mapping) -> "ChainTerm":
        unknown = sorted(set(d) - {"a", "b", "rho", "length", "scale", "motion"})
        motion = d.get("motion", {})
        if unknown or not isinstance(motion, Mapping) or set(motion) - {"s2", "k"}:
            raise EstimatorError(f"ChainTerm: unknown field(s) {unknown or sorted(motion)} (expected "
                                 f"a, b, rho, length, scale, motion {{s2, k}})")
        length = _three(np.inf if v is None else float(v) for v in d.get("length", (None,) * 3))
        return cls(a=tuple(d.get("a", (1.0,) * 3)), b=tuple(d.get("b", (0.0,) * 3)),
                   rho=float(d.get("rho", 0.0)), length=length, scale=float(d.get("scale", 0.0)),
                   motion_s2=tuple(motion.get("s2", (1.0,) * 3)), motion_k=tuple(motion.get("k", (0.0,) * 3)))


def with_chain(meas: Measurement, term: ChainTerm | None) -> Measurement:
    """``meas`` carrying ``term`` in its extras (unchanged when ``term`` is None)."""
    if term is None:
        return meas
    return dataclasses.replace(meas, extras={**meas.extras, **term.extras()})


@dataclass(frozen=True)
class ChainRows:
    """One source's chains on some grasps: per chain prefix (one row per measurement) the
    chained error ``e`` (N, 3), and the per-hop variances ``c`` with their hop index ``j``,
    stored as the prefix sums ``s0 = sum c``, ``s1 = sum j c`` (N, 3) and ``sg = sum g_L(j) c``
    (N, 3, len(L_GRID)), the grasp id, the prefix's end step and its hop index (N,), and the
    chained variance of the source's scale error ``sc`` (N, 3) (zeros without one), which
    adds to the claimed variance unscaled."""

    e: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    grasp: np.ndarray
    i1: np.ndarray
    sg: np.ndarray
    hop: np.ndarray
    sc: np.ndarray

    def claimed(self, a: np.ndarray, b: np.ndarray, length=np.inf) -> np.ndarray:
        """(N, 3) chained variance under per-axis ``a``, ``b``, ``length`` (the L_GRID column
        nearest in log, inf exactly): ``sum_j (a + 2 b g_L(j)) c_j``."""
        cols = [_l_column(v) for v in np.broadcast_to(np.asarray(length, np.float64), (3,))]
        sg = np.stack([self.sg[:, k, c] for k, c in enumerate(cols)], axis=1)
        return np.asarray(a) * self.s0 + 2.0 * np.asarray(b) * sg + self.sc


def _l_column(length: float) -> int:
    if not np.isfinite(length):
        return len(L_GRID) - 1
    return int(np.argmin(np.abs(np.log(L_GRID[:-1]) - np.log(length))))


def chain_rows(measurements: Sequence[Measurement], truth: np.ndarray, grasp: int = 0,
               scale: float = 0.0) -> ChainRows:
    """Chain prefixes of one source on one grasp. ``truth``: (T, 3) true in-hand motion since
    contact (mm, mm, rad). Informative measurements only, sorted by end step; a hop closes when
    the anchor moves to the previous measurement's end (else the chain restarts there).
    ``scale``: the source's scale error (:func:`fit_scale`), whose variance a tracker adds to
    each measurement as :func:`fusion.consistency.scale_variance` does (here from the true
    motion at the anchor)."""
    ms = sorted((m for m in measurements if informative(m)), key=lambda m: (m.i1, m.i0))
    rows_e, rows_g, rows_s, hops = [], [], [], []
    closed_e, closed_g, closed_s = np.zeros(3), np.zeros((3, len(L_GRID) + 1)), np.zeros(3)
    anchor, hop, last = None, 0, None
    for m in ms:
        if anchor is not None and m.i0 != anchor:
            if last is not None and m.i0 == last.i1:      # the previous segment is closed
                closed_e = closed_e + measurement_error(last, truth)
                closed_g = closed_g + _hop_sums(np.diag(last.covariance), hop)
                closed_s = closed_s + _scale_diag(last, truth, scale)
                hop += 1
            else:                                         # a gap: the chain restarts
                closed_e, closed_g, hop = np.zeros(3), np.zeros_like(closed_g), 0
                closed_s = np.zeros(3)
        anchor, last = m.i0, m
        rows_e.append(closed_e + measurement_error(m, truth))
        rows_g.append(closed_g + _hop_sums(np.diag(m.covariance), hop))
        rows_s.append(closed_s + _scale_diag(m, truth, scale))
        hops.append(hop)
    n = len(rows_e)
    g = np.reshape(rows_g, (n, 3, len(L_GRID) + 1))
    return ChainRows(np.reshape(rows_e, (n, 3)), g[:, :, 0], g[:, :, -1], np.full(n, grasp),
                     np.array([m.i1 for m in ms], int), g[:, :, 1:], np.array(hops, int),
                     np.reshape(rows_s, (n, 3)))


def _scale_diag(m: Measurement, truth: np.ndarray, scale: float) -> np.ndarray:
    if not scale > 0.0:
        return np.zeros(3)
    since = se2.between(truth[0], truth[m.i0])
    return np.diag(scale_covariance(m.mean, scale_variance(scale, since, m.mean)))


def _hop_sums(c: np.ndarray, hop: int) -> np.ndarray:
    """(3, 1 + len(L_GRID)) one hop's share of the prefix sums: ``c`` and ``g_L(hop) c``."""
    return c[:, None] * np.concatenate([[1.0], persistence(hop, L_GRID)])[None]


def stack(rows: Iterable[ChainRows]) -> ChainRows:
    rows = [r for r in rows if len(r.e)]
    fields = [f.name for f in dataclasses.fields(ChainRows)]
    if not rows:
        z = np.zeros((0, 3))
        return ChainRows(z, z, z, np.zeros(0, int), np.zeros(0, int),
                         np.zeros((0, 3, len(L_GRID))), np.zeros(0, int), z)
    return ChainRows(*(np.concatenate([getattr(r, f) for r in rows]) for f in fields))


def fit_axis(rows: ChainRows, axis: int, *, target: float = COVERAGE_TARGET,
             trim: float = TRIM) -> tuple[float, float, float]:
    """``(a, b, L)`` of one axis: the least inflation (mean log claimed variance, each grasp
    weighing the same) for which in every hop bin (:data:`HOP_EDGES`: the level, the growth and
    the persistence show at different chain lengths) the grasps' shares of chained errors inside
    their 95 % interval (``e^2 / claimed <= 3.84``) average at least ``target``, the worst
    ``floor(trim x grasps)`` of the bin left out (:data:`TRIM`). Grid search over ``b`` and
    ``L``, the least ``a`` by bisection (coverage grows with ``a``). A finite ``L`` must lie
    inside the hop range of at least :data:`MIN_BIN_GRASPS` grasps (beyond it the data cannot
    tell a lasting bias from a fading one: ``inf``, the cautious reading). Coverage rather than
    the mean: the chained errors are heavy-tailed across grasps, and a coverage target with a
    margin (:data:`COVERAGE_TARGET`) carries better to unknown objects."""
    e2, s0, sg, sc = rows.e[:, axis] ** 2, rows.s0[:, axis], rows.sg[:, axis, :], rows.sc[:, axis]
    gid, gbin = _groups(rows.grasp, rows.hop)
    w, reach = _weights(rows.grasp), _reach(rows.grasp, rows.hop)
    # nothing meets the target: the widest lasting term (B_GRID ends with its negative values,
    # which need a finite L)
    best, best_cost = (float(A_GRID[-1]), float(B_GRID.max()), np.inf), np.inf
    for col, length in enumerate(L_GRID):
        if np.isfinite(length) and length >= reach:
            continue
        for b in B_GRID:
            if b == 0.0 and np.isfinite(length) or b < 0.0 and not np.isfinite(length):
                continue                    # L means nothing without a bias; cancelling needs L
            extra = 2.0 * b * sg[:, col] + sc
            # with b < 0 every hop's factor a + 2 b g_L(j) > a + 2 b L stays above the floor
            first = int(np.searchsorted(A_GRID, CHAIN_FLOOR - 2.0 * b * length)) if b < 0 else 0
            if first >= len(A_GRID):
                continue
            k = _least_a(e2, s0, extra, gid, gbin, target=target, trim=trim, first=first)
            if k is None:
                continue
            cost = float(np.sum(w * np.log(np.maximum(A_GRID[k] * s0 + extra, 1e-300))) / np.sum(w))
            if cost < best_cost:
                best, best_cost = (float(A_GRID[k]), float(b), float(length)), cost
    return best


def _least_a(e2, s0, extra, gid, gbin, *, target: float, trim: float, first: int = 0) -> int | None:
    """Index (from ``first``) of the least ``a`` on :data:`A_GRID` meeting the target (None:
    none does)."""
    def ok(k: int) -> bool:
        inside = e2 <= CHI2_1_95 * np.maximum(A_GRID[k] * s0 + extra, 1e-300)
        return _trimmed_coverage(inside, gid, gbin, trim) >= target

    lo, hi = first, len(A_GRID) - 1
    if not ok(hi):
        return None
    if ok(lo):
        return lo
    while hi - lo > 1:                                     # ok(hi), not ok(lo)
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def _trimmed_coverage(inside: np.ndarray, gid: np.ndarray, gbin: np.ndarray, trim: float) -> float:
    """The least over hop bins of the trimmed mean over grasps of their coverage in the bin."""
    cov = np.bincount(gid, weights=inside, minlength=len(gbin)) / np.bincount(gid, minlength=len(gbin))
    worst = np.inf
    for b in np.unique(gbin):
        c = np.sort(cov[gbin == b])
        worst = min(worst, float(np.mean(c[int(np.floor(trim * len(c))):])))
    return worst


def _groups(grasp: np.ndarray, hop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row its (grasp, hop bin) group (N,), and each group's bin: bins of :data:`HOP_EDGES`
    reached by fewer than :data:`MIN_BIN_GRASPS` grasps join the bin before them."""
    raw = np.searchsorted(HOP_EDGES, hop, side="right") - 1
    for k in range(len(HOP_EDGES) - 1, 0, -1):
        if len(np.unique(grasp[raw == k])) < MIN_BIN_GRASPS:
            raw[raw == k] = k - 1
    pairs, gid = np.unique(np.stack([grasp, raw], axis=1), axis=0, return_inverse=True)
    return gid.ravel(), pairs[:, 1]


def _reach(grasp: np.ndarray, hop: np.ndarray) -> float:
    """The hop count that at least :data:`MIN_BIN_GRASPS` grasps reach (0 if fewer grasps)."""
    most = np.sort([hop[grasp == g].max() for g in np.unique(grasp)])[::-1]
    return float(most[MIN_BIN_GRASPS - 1]) if len(most) >= MIN_BIN_GRASPS else 0.0


def _weights(grasp: np.ndarray) -> np.ndarray:
    _, inv, counts = np.unique(grasp, return_inverse=True, return_counts=True)
    return 1.0 / counts[inv]


def fit_chain(rows: ChainRows, *, target: float = COVERAGE_TARGET, trim: float = TRIM) -> ChainTerm:
    """The :class:`ChainTerm` (``rho`` 0) of one source's chained residuals (``target``,
    ``trim``: see :func:`fit_axis`)."""
    if len(np.unique(rows.grasp)) < 2:
        raise EstimatorError(f"fit_chain: chained residuals of at least 2 grasps needed, got "
                             f"{len(np.unique(rows.grasp))}")
    fits = [fit_axis(rows, k, target=target, trim=trim) for k in range(3)]
    return ChainTerm(a=_three(f[0] for f in fits), b=_three(f[1] for f in fits),
                     length=_three(f[2] for f in fits))


def _three(values: Iterable[float]) -> tuple[float, float, float]:
    """Per-axis values (x, y, theta) as the 3-tuple a :class:`ChainTerm` field holds."""
    x, y, theta = (float(v) for v in values)
    return x, y, theta


def shared_rho(a: ChainRows, b: ChainRows, term_a: ChainTerm, term_b: ChainTerm) -> float:
    """Correlation (clipped to [0, 1]) of two sources' normalised chained errors at the steps
    both reach, pooled over axes and grasps: the share of their errors they have in common."""
    za = a.e / np.sqrt(a.claimed(np.asarray(term_a.a), np.asarray(term_a.b), term_a.length))
    zb = b.e / np.sqrt(b.claimed(np.asarray(term_b.a), np.asarray(term_b.b), term_b.length))
    where = {(int(g), int(i)): k for k, (g, i) in enumerate(zip(b.grasp, b.i1))}
    pairs = [(k, where[(int(g), int(i))]) for k, (g, i) in enumerate(zip(a.grasp, a.i1))
             if (int(g), int(i)) in where]
    if not pairs:
        return 0.0
    ia, ib = np.array(pairs).T
    x, y = za[ia].ravel(), zb[ib].ravel()
    r = float(np.sum(x * y) / np.sqrt(max(np.sum(x * x) * np.sum(y * y), 1e-300)))
    return float(np.clip(r, 0.0, 1.0))



def motion_shares(measurements: Sequence[Measurement], truth: np.ndarray, *,
                  min_mm: float = SCALE_MIN_MM) -> tuple[np.ndarray, np.ndarray]:
    """Translation errors along and across the true motion as shares of it, (n,) each: of the
    informative measurements spanning at least ``min_mm`` of true translation, each ``i0 ->
    i1`` against ``inv(truth_i0) . truth_i1`` (``truth`` (T, 3), the motion since contact):
    ``e . t / |t|^2`` and ``(e x t) / |t|^2``."""
    pairs = [(m.mean[:2], true_motion(m, truth)[:2]) for m in measurements
             if informative(m)]
    pairs = [(z, t) for z, t in pairs if float(t @ t) >= min_mm ** 2]
    if not pairs:
        return np.zeros(0), np.zeros(0)
    z, t = (np.array(x) for x in zip(*pairs))
    e, n = z - t, np.sum(t * t, axis=1)
    return np.sum(e * t, axis=1) / n, (e[:, 0] * t[:, 1] - e[:, 1] * t[:, 0]) / n


def scale_share(measurements: Sequence[Measurement], truth: np.ndarray, *,
                min_mm: float = SCALE_MIN_MM) -> float | None:
    """One grasp's scale error of a source: the median of its errors along the true motion as
    shares of it (:func:`motion_shares`); None with fewer than :data:`SCALE_MIN_MEASUREMENTS`
    of them."""
    along, _ = motion_shares(measurements, truth, min_mm=min_mm)
    return float(np.median(along)) if len(along) >= SCALE_MIN_MEASUREMENTS else None


def fit_scale(shares: Iterable[float | None]) -> float:
    """A source's scale error (1 sigma): the root mean square of the grasps' scale errors
    (:func:`scale_share`): a share that is the same on every hop of a grasp and differs between
    objects (docs/robustness.md section 14). 0 with fewer than :data:`SCALE_MIN_GRASPS` grasps."""
    s = np.array([v for v in shares if v is not None], np.float64)
    return float(np.sqrt(np.mean(s * s))) if len(s) >= SCALE_MIN_GRASPS else 0.0
