"""The tracker interface and the bookkeeping every back-end shares.

A tracker estimates the in-hand pose change ``dp_t`` (object pose at step t relative to contact,
hand frame, mm/mm/rad) from relative ``Measurement``s of any source and span. The pre-grasp prior
is kept apart and composed at output (:mod:`fusion.api`), so trackers are usually started with
``dp_0 = 0`` and a tiny covariance (``exact_start``).

Motion model between consecutive steps: a body-frame random walk ``dp_{t+1} = dp_t . exp(w)``,
``w ~ N(0, Q)``, ``Q = diag(process_sigma)^2`` per step. It keeps every step determined when a
frame is missing (the covariance then grows by Q per step) and is weak next to real measurements
(default 5 mm, 0.1 rad per step). Covariances are in the tangent space of the pose (gtsam order).
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod

import numpy as np

from fusion.consistency import (SCALE_SIGMA, SCALE_VAR, chain_factors, chained_covariance, first_hop,
                                has_motion_term, informative, motion_scaled, window_motion,
                                scale_variance)
from fusion.errors import FusionError
from fusion.health import TrackerHealth

# single-pose SE(2) helpers, re-exported for the back-ends
from fusion.pose1 import (  # noqa: F401
    adjoint_inv1,
    between1,
    between_covariance,
    compose1,
    log1,
    relative_from_marginals,
    wrap1,
)
from fusion.robust import project
from fusion.trackers.robust_step import RobustStep
from fusion.types import Measurement, PoseEstimate, derived

DEFAULT_PROCESS_SIGMA = (5.0, 5.0, 0.1)   # mm, mm, rad per step
CHI2_3_999 = 16.266                       # chi-square(3) 99.9 % quantile: the default gate


#: the covariance of :func:`exact_start` (mm^2, mm^2, rad^2): a numerical stand-in for zero
EXACT_START_COVARIANCE = (1e-6, 1e-6, 1e-10)


def exact_start(stamp: float = 0.0) -> PoseEstimate:
    """``dp_0 = 0`` with a covariance small enough to be exact yet well-conditioned for gtsam."""
    return PoseEstimate(pose=np.zeros(3), covariance=np.diag(EXACT_START_COVARIANCE), stamp=stamp)


def is_exact(cov: np.ndarray) -> bool:
    """Whether the (3, 3) ``cov`` is at most :func:`exact_start`'s (every eigenvalue of the
    per-axis scaled matrix <= 1): a start that stands for an exactly known pose."""
    s = np.sqrt(np.asarray(EXACT_START_COVARIANCE))
    return bool(np.linalg.eigvalsh(np.asarray(cov) / np.outer(s, s)).max() <= 1.0 + 1e-9)


class Tracker(ABC):
    """Streaming estimator of in-hand pose changes; all arguments keyword-only.

    ``start`` sets the state at ``index`` from ``prior``; ``advance`` declares the steps up to
    ``index`` (stamp in seconds); ``add`` offers a measurement and returns whether it was
    taken; ``estimate`` returns the pose at ``index`` (None = newest step); ``smooth`` returns
    offline estimates ``(T, 3)`` poses and ``(T, 3, 3)`` covariances for steps start..newest.
    """

    name: str = "tracker"
    health: TrackerHealth

    @abstractmethod
    def start(self, *, prior: PoseEstimate, index: int = 0) -> None: ...

    @abstractmethod
    def advance(self, *, index: int, stamp: float) -> None: ...

    @abstractmethod
    def add(self, *, measurement: Measurement) -> bool: ...

    @abstractmethod
    def current(self, *, index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Unvalidated fast path of :meth:`estimate`: pose (3,) and tangent covariance (3, 3)."""

    @abstractmethod
    def estimate(self, *, index: int | None = None) -> PoseEstimate: ...

    @abstractmethod
    def smooth(self) -> tuple[np.ndarray, np.ndarray]: ...

    @property
    @abstractmethod
    def index(self) -> int: ...


class BaseTracker(Tracker):
    """Shared logic: argument checks, step and stamp guards, robust fusion, health counters.

    Back-ends implement ``_start``, ``_advance_one(i, stamp)``, ``_has(i)``, ``_predict(i) ->
    (pose, cov)`` (cheap current belief at step i), ``_add(m)``, ``_current(index)`` and
    ``_smooth()``; ``_relative(i, j)`` (belief of j relative to i) has a generic default.

    ``gate_chi2``: the chi-square(3) threshold of every robust test (None: no robust fusion,
    every measurement fused as it comes). With a gate, ``add`` buffers the measurement and the
    step's measurements are resolved together (:mod:`fusion.robust`, :mod:`fusion.trackers.robust_step`)
    at the next ``advance``, ``current``, ``estimate`` or ``smooth``: cross-estimator
    disagreement over the common span, consensus or widened mixture, per-source reliability,
    then dynamic covariance scaling against the track (a measurement beyond ~31 sigma is
    refused as ``outlier``; anything less is down-weighted, never dropped).
    Guards: a measurement ending after the newest step is refused (``future``); a stamp that is
    not after the previous one is held at the previous one (``nonincreasing_stamp``).
    """

    def __init__(self, *, process_sigma: tuple[float, float, float] = DEFAULT_PROCESS_SIGMA,
                 gate_chi2: float | None = CHI2_3_999) -> None:
        sig = np.asarray(process_sigma, dtype=np.float64)
        if sig.shape != (3,) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise FusionError(f"process_sigma: expected 3 positive values (mm, mm, rad), got {process_sigma}")
        if gate_chi2 is not None and not gate_chi2 > 0:
            raise FusionError(f"gate_chi2: expected a positive threshold or None, got {gate_chi2}")
        self.q = np.diag(sig ** 2)
        self.gate_chi2 = gate_chi2
        self.health = TrackerHealth()
        self._index = -1
        self._first = 0
        self._stamps: dict[int, float] = {}
        self._pending: list[Measurement] = []

    @property
    def index(self) -> int:
        return self._index

    def start(self, *, prior: PoseEstimate, index: int = 0) -> None:
        if not isinstance(prior, PoseEstimate):
            raise FusionError(f"start: prior must be a PoseEstimate, got {type(prior).__name__}")
        if index < 0:
            raise FusionError(f"start: index must be >= 0, got {index}")
        self.health.reset()
        self._index = self._first = int(index)
        self._stamps = {self._index: prior.stamp}
        self._pending = []
        self._anchors: dict[str, tuple[int, int, bool]] = {}   # source -> (i0, i1, sliding)
        self._hops: dict[str, tuple[int, int, int]] = {}   # source -> (anchor, hop, end): chain terms
        self._tested: dict[int, tuple[Measurement, Measurement]] = {}   # pending -> its first-hop claim
        self.fusion = RobustStep(self)
        self._start(prior)

    def _require_started(self) -> None:
        if self._index < 0:
            raise FusionError(f"{self.name}: call start(prior=...) first")

    def advance(self, *, index: int, stamp: float) -> None:
        """Create steps ``newest+1 .. index``; skipped steps count as missing frames. A stamp not
        after the newest one is held there (counted, flagged): output stamps never go back."""
        self._require_started()
        self._resolve()
        index = int(index)
        if index <= self._index:
            return
        last_stamp = self._stamps[self._index]
        stamp = float(stamp) if np.isfinite(stamp) else last_stamp
        n = index - self._index
        self.health.step = index
        if not stamp > last_stamp and np.isfinite(stamp):
            self.health.event("stamp")
            stamp = last_stamp
        self.health.missing(n - 1)
        for k in range(1, n + 1):
            i = self._index + 1
            self._stamps[i] = last_stamp + (stamp - last_stamp) * k / n
            self._advance_one(i, self._stamps[i])
            self._index = i
        self.health.step = index

    def add(self, *, measurement: Measurement) -> bool:
        """Offer one measurement; True when it was taken into the step's fusion (the robust
        resolution may still down-weight it: see ``health.counters()``)."""
        self._require_started()
        m = measurement
        if not math.isfinite(sum(m.mean.tolist()) + sum(m.covariance.ravel().tolist())):
            self.health.reject("nonfinite")
            return False
        if m.i1 > self._index:   # ends after the current step: refused, never a jump ahead
            self.health.reject("future")
            return False
        if m.i0 < self._first or not self._has(m.i1):
            self.health.reject("stale")
            return False
        m = self._motion_termed(m)
        self._note_anchor(m)
        m = self._chained(m)
        reanchored = not self._has(m.i0)
        if reanchored:
            c = self._reanchor_to(m.i0)
            if c is None:
                self.health.reject("stale")
                return False
            m = self._reanchor(m, c)
        if self.gate_chi2 is None:
            self._commit(m, [m], None)
            return True
        self._pending.append(m)
        if not reanchored and m is not measurement:   # a re-anchored one is tested as chained: conservative
            self._tested[id(m)] = (m, first_hop(measurement))
        return True

    def tested(self, m: Measurement) -> Measurement:
        """What the robust tests weigh pending ``m`` by: its source's claim for one hop
        (:func:`fusion.consistency.first_hop`), not the chained covariance it is fused with."""
        got = self._tested.get(id(m))
        return got[1] if got is not None and got[0] is m else m

    def _note_anchor(self, m: Measurement) -> None:
        """Remember each source's newest anchor and whether it slides with the steps (a window
        estimator) or stays (a keyframe): the back-ends keep those steps (see ``_protected``)."""
        prev = self._anchors.get(m.source)
        sliding = prev is not None and m.i1 - m.i0 > 1 and m.i0 - prev[0] == m.i1 - prev[1] > 0
        self._anchors[m.source] = (m.i0, m.i1, sliding)

    def _motion_termed(self, m: Measurement) -> Measurement:
        """``m`` with its source's motion term (``extras``, :func:`fusion.consistency.motion_scaled`),
        the regressor being the window's motion as the belief over ``i0 .. i1 - 1`` (the steps
        already fused, extrapolated to the span) and ``m`` itself tell it together
        (:func:`fusion.consistency.window_motion`); ``m`` alone where the belief does not hold
        those steps or the window is one step long. What is fused carries the term; the robust
        tests keep the claim without it (:meth:`tested`): the term turns a fast window's
        shrinkage, an error that follows the motion, into variance so that fusion weighs the
        window less, and a window that reads the motion short must still fail against the
        others (docs/robustness.md section 18)."""
        if not has_motion_term(m):
            return m
        j, belief, cov = m.i1 - 1, None, None
        if j > m.i0 and self._has(m.i0) and self._has(j):
            f = (m.i1 - m.i0) / (j - m.i0)
            rel, rel_cov = self._relative(m.i0, j)
            belief, cov = rel * f, rel_cov * (f * f)
        return motion_scaled(m, *window_motion(m.mean, m.covariance, belief, cov))

    def _chained(self, m: Measurement) -> Measurement:
        """``m`` with its source's chained-error model applied (``extras`` from
        :mod:`estimators.chain_calibration`): the covariance of the source's ``j``-th hop (anchor
        change) since start scaled by ``a + 2 b g_L(j)`` per axis (``g_L(j) = L (1 - exp(-j /
        L))``, ``j`` where the term has no persistence ``L``: :func:`fusion.consistency.chain_factor`),
        so that the chain of independent factors claims the variance its correlated errors have.
        Lost measurements are left as they are and do not count as hops; a new anchor that is
        not the source's previous end (a gap: lost steps, a restart) begins a new chain at hop
        0, as the fit counts them (:func:`estimators.chain_calibration.chain_rows`). Then the
        source's scale error, if it has one (:meth:`_scale_var`)."""
        if not informative(m):
            return m
        anchor, hop, end = self._hops.get(m.source, (m.i0, 0, m.i1))
        if m.i0 != anchor:
            hop = hop + 1 if m.i0 == end else 0
        self._hops[m.source] = (m.i0, hop, m.i1)
        f, var = chain_factors(m.extras, hop), self._scale_var(m)
        if f == (1.0, 1.0, 1.0) and not var > 0.0:
            return m
        # a positive diagonal congruence plus a PSD term of a checked covariance: no re-check
        cov = chained_covariance(m.covariance, f, m.mean, var)
        return derived(m, covariance=cov, extras={**m.extras, SCALE_VAR: var} if var > 0.0 else None)

    def _scale_var(self, m: Measurement) -> float:
        """The variance (mm^2) of ``m``'s source's shared scale error (``extras["scale_sigma"]``,
        :func:`fusion.consistency.scale_variance` from the belief at its anchor; 0 without one),
        added along its translation and recorded as ``extras["scale_var"]`` so that sources
        sharing it are not counted as independent
        (:func:`fusion.trackers.robust_step.shared_input_scaled`)."""
        sigma = float(m.extras.get(SCALE_SIGMA, 0.0))
        if not sigma > 0.0:
            return 0.0
        anchor, first = self._anchor_pose(m.i0), self._anchor_pose(self._first)
        since = np.zeros(3) if anchor is None or first is None else between1(first, anchor)
        return scale_variance(sigma, since, m.mean)

    def _anchor_pose(self, i: int) -> np.ndarray | None:
        """The belief's pose (3,) at step ``i`` (None when the back-end no longer holds it)."""
        return self._predict(i)[0] if self._has(i) else None

    def _reanchor_to(self, i: int) -> int | None:
        """A step to re-anchor a measurement from the no longer held step ``i`` onto (None:
        stale). Back-ends with a window override it."""
        return None

    def _reanchor(self, m: Measurement, c: int) -> Measurement:
        """``m`` (``i0 -> i1``) seen from step ``c`` through the belief of ``c`` relative to ``i0``."""
        rel, rel_cov = self._relative(m.i0, c)
        z, cov = project(rel, rel_cov, m.mean, m.covariance)
        return dataclasses.replace(m, mean=z, covariance=0.5 * (cov + cov.T), i0=c,
                                   t0=min(self._stamp(c), m.t1))

    def _protected(self) -> set[int]:
        """Steps an estimator will refer to again: the first step (loop closures), each source's
        newest anchor, and for sliding windows every step after it."""
        keep = {self._first}
        for a, _, sliding in self._anchors.values():
            keep.update(range(a + 1, self._index + 1) if sliding else (a,))
            keep.add(a)
        return keep

    def _commit(self, m: Measurement, originals: list[Measurement], nis: float | None) -> None:
        if self._add(m):
            for _ in originals:
                self.health.accept(nis=nis)
        else:
            for _ in originals:
                self.health.reject("solver")

    def _resolve(self) -> None:
        """Fuse the buffered measurements, one group per end step (robust_step)."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        for i1 in sorted({m.i1 for m in pending}):
            self.fusion.fuse([m for m in pending if m.i1 == i1])
        self._tested.clear()

    def _relative(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Belief of step ``j`` relative to step ``i`` (pose, tangent covariance). Generic: the
        marginals' difference ``C_j - Ad C_i Ad^T`` (exact for a Markov chain), clipped PSD."""
        return relative_from_marginals(*self._predict(i), *self._predict(j), floor=1e-12)

    def current(self, *, index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        self._require_started()
        self._resolve()
        return self._current(index)

    def smooth(self) -> tuple[np.ndarray, np.ndarray]:
        self._require_started()
        self._resolve()
        return self._smooth()

    def estimate(self, *, index: int | None = None) -> PoseEstimate:
        i = self._check_index(index)
        pose, cov = self.current(index=i)
        return PoseEstimate(pose=pose, covariance=cov, stamp=self._stamp(i))

    def _innovation(self, m: Measurement) -> float:
        """Squared Mahalanobis distance of ``m`` from the current belief (cheap, conservative)."""
        p0, c0 = self._predict(m.i0)
        p1, c1 = self._predict(m.i1)
        h = between1(p0, p1)
        r = log1(between1(h, m.mean))
        s = between_covariance(h, c0, c1) + m.covariance
        try:
            return float(r @ np.linalg.solve(s, r))
        except np.linalg.LinAlgError:
            return float("inf")

    def _stamp(self, index: int) -> float:
        return self._stamps.get(index, self._stamps[self._index])

    def _check_index(self, index: int | None) -> int:
        self._require_started()
        i = self._index if index is None else int(index)
        if not self._first <= i <= self._index:
            raise FusionError(f"{self.name}: index {i} outside the tracked steps "
                              f"{self._first}..{self._index}")
        return i

    @abstractmethod
    def _start(self, prior: PoseEstimate) -> None: ...

    @abstractmethod
    def _advance_one(self, i: int, stamp: float) -> None: ...

    @abstractmethod
    def _has(self, i: int) -> bool: ...

    @abstractmethod
    def _predict(self, i: int) -> tuple[np.ndarray, np.ndarray]: ...

    @abstractmethod
    def _add(self, m: Measurement) -> bool: ...

    @abstractmethod
    def _current(self, index: int | None) -> tuple[np.ndarray, np.ndarray]: ...

    @abstractmethod
    def _smooth(self) -> tuple[np.ndarray, np.ndarray]: ...
