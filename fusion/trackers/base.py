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

import math
from abc import ABC, abstractmethod

import numpy as np

from fusion.errors import FusionError
from fusion.health import TrackerHealth
from fusion.types import Measurement, PoseEstimate

DEFAULT_PROCESS_SIGMA = (5.0, 5.0, 0.1)   # mm, mm, rad per step
CHI2_3_999 = 16.266                       # chi-square(3) 99.9 % quantile: the default gate


def exact_start(stamp: float = 0.0) -> PoseEstimate:
    """``dp_0 = 0`` with a covariance small enough to be exact yet well-conditioned for gtsam."""
    return PoseEstimate(pose=np.zeros(3), covariance=np.diag([1e-6, 1e-6, 1e-10]), stamp=stamp)


# Single-pose SE(2) on Python floats: the per-step hot path (fusion.se2 is batched numpy and
# costs ~10 us per call on one pose). Cross-checked against fusion.se2 in tests/test_trackers.py.
def wrap1(t: float) -> float:
    return (t + math.pi) % (2.0 * math.pi) - math.pi


def compose1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, at = a.tolist()
    bx, by, bt = b.tolist()
    c, s = math.cos(at), math.sin(at)
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, wrap1(at + bt)])


def between1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, at = a.tolist()
    bx, by, bt = b.tolist()
    c, s = math.cos(at), math.sin(at)
    dx, dy = bx - ax, by - ay
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap1(bt - at)])


def log1(p: np.ndarray) -> np.ndarray:
    x, y, t = p.tolist()
    t = wrap1(t)
    if abs(t) < 1e-5:
        a, b = 1.0 - t * t / 6.0, t / 2.0 - t ** 3 / 24.0
    else:
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t
    det = a * a + b * b
    return np.array([(a * x + b * y) / det, (-b * x + a * y) / det, t])


def adjoint_inv1(p: np.ndarray) -> np.ndarray:
    """``Ad(inv(p))`` (3, 3), gtsam tangent order."""
    x, y, t = p.tolist()
    c, s = math.cos(t), math.sin(t)
    ix, iy = -(c * x + s * y), s * x - c * y   # inv(p) translation; its angle is -t
    return np.array([[c, s, iy], [-s, c, -ix], [0.0, 0.0, 1.0]])


def between_covariance(mean: np.ndarray, cov0: np.ndarray, cov1: np.ndarray) -> np.ndarray:
    """Covariance of ``h = inv(p0) . p1`` (tangent of h) from marginals, cross terms ignored.

    ``p0 . exp(a)`` moves h by ``-Ad(inv(h)) a``; ``p1 . exp(b)`` by ``b``. Ignoring the
    (usually positive) cross-covariance overestimates the spread: a conservative gate.
    """
    ad = adjoint_inv1(mean)
    return ad @ cov0 @ ad.T + cov1


class Tracker(ABC):
    """Streaming estimator of in-hand pose changes; all arguments keyword-only.

    ``start`` sets the state at ``index`` from ``prior``; ``advance`` declares the steps up to
    ``index`` (stamp in seconds); ``add`` offers a measurement and returns whether it was
    accepted; ``estimate`` returns the pose at ``index`` (None = newest step); ``smooth`` returns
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
    """Shared logic: argument checks, step bookkeeping, Mahalanobis gate, health counters.

    Back-ends implement ``_start``, ``_advance_one(i, stamp)``, ``_has(i)``,
    ``_predict(i) -> (pose, cov)`` (cheap current belief at step i) and ``_add(m)``.
    ``gate_chi2``: reject a measurement whose innovation squared Mahalanobis distance exceeds it
    (None disables the gate).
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
        self._start(prior)

    def _require_started(self) -> None:
        if self._index < 0:
            raise FusionError(f"{self.name}: call start(prior=...) first")

    def advance(self, *, index: int, stamp: float) -> None:
        """Create steps ``newest+1 .. index``; skipped steps count as missing frames."""
        self._require_started()
        index = int(index)
        if index <= self._index:
            return
        last_stamp = self._stamps[self._index]
        stamp = float(stamp) if np.isfinite(stamp) else last_stamp
        n = index - self._index
        self.health.step = index
        self.health.missing(n - 1)
        for k in range(1, n + 1):
            i = self._index + 1
            self._stamps[i] = last_stamp + (stamp - last_stamp) * k / n
            self._advance_one(i, self._stamps[i])
            self._index = i
        self.health.step = index

    def add(self, *, measurement: Measurement) -> bool:
        """Offer one measurement; returns True when it became part of the estimate."""
        self._require_started()
        m = measurement
        if not np.isfinite(float(m.mean.sum()) + float(m.covariance.sum())):
            self.health.reject("nonfinite")
            return False
        if m.i1 > self._index:
            self.advance(index=m.i1, stamp=m.t1)
        if m.i0 < self._first or not (self._has(m.i0) and self._has(m.i1)):
            self.health.reject("stale")
            return False
        nis = self._innovation(m)
        if self.gate_chi2 is not None and not nis <= self.gate_chi2:
            self.health.reject("outlier")
            return False
        if not self._add(m):
            self.health.reject("solver")
            return False
        self.health.accept(nis=nis)
        return True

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
