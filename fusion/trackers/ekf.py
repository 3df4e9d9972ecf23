"""EKF tracker with delayed-state cloning (filterpy, or a lean numpy path with the same math).

State: the poses of the last ``slots`` steps stacked, ``(x, y, theta)`` each (additive vector
parameterisation, mm/mm/rad). Advancing a step clones the newest pose into a free slot and adds
the motion model's noise (the filterpy ``predict`` with a copy matrix F). A measurement from
``i0`` to ``i1`` updates the two slots it links through ``h = inv(x_i0) . x_i1`` with its
analytic Jacobians; ``i0`` the previous step is odometry-style, ``i0`` an older keyframe is the
delayed-state case, both one code path. The update is linearised IEKF-style at a
chosen point: a fresh clone sits at ``x_i0``, where ``dh/dtheta_i0`` (the lever arm) vanishes, so
a plain EKF would lose the translation-rotation correlation that dead reckoning has (NEES 12 instead
of 3 in a 60-step test); the first measurement into a clone is therefore linearised at
``x_i0 . z``, the point a second Gauss-Newton iteration would reach (``iterations`` adds more). The angle residual is wrapped. Slots are recycled oldest
step first, except the steps the estimators will refer to again (``BaseTracker._protected``:
each source's newest anchor -- a keyframe however old --, every step of a sliding window such as
DGML's, and the first step); when all slots are so referenced the state grows by ``GROW`` slots
(up to ``max_slots``), so that clone slots follow the estimators' keyframe spans and no
measurement is dropped as stale. ``slots`` is the starting size (24 covers DGML's windowed
measurements, which span ``window - 1`` = 19 steps).

Covariances enter and leave in the tangent space (gtsam convention): a pose perturbation
``p . exp(xi)`` is the vector perturbation ``Rb(theta) xi`` to first order, so
``P_vec = Rb P_tan Rb^T``. The update is ``P - K S K^T``, the Joseph form's value at the optimal
gain, as one exactly symmetric rank-3 product (the filterpy back-end computes the Joseph form).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from fusion.errors import FusionError
from fusion.se2 import wrap_angle
from fusion.pose1 import inv3, mahalanobis3
from fusion.trackers.base import (
    CHI2_3_999,
    DEFAULT_PROCESS_SIGMA,
    BaseTracker,
    compose1,
    wrap1,
)
from fusion.types import Measurement, PoseEstimate

BACKENDS = ("numpy", "filterpy")
GROW = 4   # slots added at a time when every clone is still referenced


def _rb(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def chol3(s: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor (3, 3) of the SPD 3x3 ``s`` (its upper triangle) in scalar
    arithmetic; ``LinAlgError`` when a pivot is not positive."""
    (a, b, c), (_, e, f), (_, _, i) = s.tolist()
    if not a > 0.0:
        raise np.linalg.LinAlgError("matrix is not positive definite")
    l00 = math.sqrt(a)
    l10, l20 = b / l00, c / l00
    d1 = e - l10 * l10
    if not d1 > 0.0:
        raise np.linalg.LinAlgError("matrix is not positive definite")
    l11 = math.sqrt(d1)
    l21 = (f - l20 * l10) / l11
    d2 = i - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return np.array([[l00, 0.0, 0.0], [l10, l11, 0.0], [l20, l21, math.sqrt(d2)]])


def _offset(x: np.ndarray, xl: np.ndarray) -> np.ndarray:
    """``x - xl`` (3,), the angle wrapped: the IEKF's step from the linearisation point."""
    d = x - xl
    d[2] = wrap1(float(d[2]))
    return d


def between_jacobians(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``h = inv(a) . b`` (3,) and its Jacobians (3, 3) w.r.t. the vectors ``a`` and ``b``."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    c, s = math.cos(a2), math.sin(a2)
    dx, dy = b0 - a0, b1 - a1
    h = np.array([c * dx + s * dy, -s * dx + c * dy, wrap1(b2 - a2)])
    ha = np.array([[-c, -s, -s * dx + c * dy], [s, -c, -c * dx - s * dy], [0.0, 0.0, -1.0]])
    hb = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return h, ha, hb


class EKFTracker(BaseTracker):
    """EKF over the last ``slots`` step poses; ``backend`` "numpy" (lean) or "filterpy"."""

    name = "ekf"

    def __init__(self, *, process_sigma: tuple[float, float, float] = DEFAULT_PROCESS_SIGMA,
                 gate_chi2: float | None = CHI2_3_999, slots: int = 24, backend: str = "numpy",
                 iterations: int = 1, max_slots: int = 256) -> None:
        super().__init__(process_sigma=process_sigma, gate_chi2=gate_chi2)
        if backend not in BACKENDS:
            raise FusionError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if int(slots) < 2:
            raise FusionError(f"slots: expected >= 2, got {slots}")
        if int(iterations) < 1:
            raise FusionError(f"iterations: expected >= 1, got {iterations}")
        self.slots, self.backend, self.iterations = int(slots), backend, int(iterations)
        self.max_slots = max(int(max_slots), self.slots)
        self._slots0 = self.slots

    # ------------------------------------------------------------------ state
    def _start(self, prior: PoseEstimate) -> None:
        self.slots = self._slots0
        self._recent = 1   # newest steps kept (see _advance_one)
        n = 3 * self.slots
        self._x, self._p = np.zeros(n), np.zeros((n, n))
        self._slot_of: dict[int, int] = {}
        self._index_of: dict[int, int] = {}
        self._fresh: set[int] = set()    # clones that no measurement has updated yet
        self._hist: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._x[:3] = prior.pose
        rb = _rb(prior.pose[2])
        self._p[:3, :3] = rb @ prior.covariance @ rb.T
        self._bind(self._index, 0)
        if self.backend == "filterpy":
            self._kf = ExtendedKalmanFilter(dim_x=n, dim_z=3)

    def _bind(self, i: int, slot: int) -> None:
        old = self._index_of.pop(slot, None)
        if old is not None:   # keep the raw block; converted to the tangent on demand
            sl = slice(3 * slot, 3 * slot + 3)
            self._hist[old] = (self._x[sl].copy(), self._p[sl, sl].copy())
            del self._slot_of[old]
        self._slot_of[i], self._index_of[slot] = slot, i

    def _read(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        sl = slice(3 * slot, 3 * slot + 3)
        return self._tangent(self._x[sl].copy(), self._p[sl, sl])

    @staticmethod
    def _tangent(pose: np.ndarray, p_vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rb = _rb(float(pose[2]))
        cov = rb.T @ p_vec @ rb
        return pose, 0.5 * (cov + cov.T)

    def _advance_one(self, i: int, stamp: float) -> None:
        cur = self._slot_of[i - 1]
        new = next((s for s in range(self.slots) if s not in self._index_of), None)
        if new is None:
            # also the newest steps over the longest span seen that fits the starting slots: a
            # keyframe estimator's next anchor may be any of them before its pattern is known
            keep = self._protected() | set(range(i - self._recent, i))
            old = [j for j in self._slot_of if j != i - 1 and j not in keep]
            if old:
                new = self._slot_of[min(old)]
            elif len(self._slot_of) < self.max_slots:
                new = self._grow()
            else:   # every slot referenced and at the ceiling: recycle the oldest anyway
                new = self._slot_of[min(j for j in self._slot_of if j != i - 1)]
        self._bind(i, new)
        self._fresh.add(i)
        src, dst = slice(3 * cur, 3 * cur + 3), slice(3 * new, 3 * new + 3)
        rb = _rb(self._x[src][2])
        q = rb @ self.q @ rb.T
        q = 0.5 * (q + q.T)   # P stays exactly symmetric (the updates are)
        if self.backend == "filterpy":
            kf = self._kf
            f = np.eye(len(self._x))
            f[dst, :] = 0.0
            f[dst, src] = np.eye(3)
            qa = np.zeros_like(self._p)
            qa[dst, dst] = q
            kf.x, kf.P, kf.F, kf.Q = self._x.reshape(-1, 1), self._p, f, qa
            kf.predict()
            self._x, self._p = kf.x.ravel().copy(), np.array(kf.P)
        else:
            self._x[dst] = self._x[src]
            self._p[dst, :] = self._p[src, :]
            self._p[:, dst] = self._p[:, src]
            self._p[dst, dst] += q

    def _grow(self) -> int:
        """Add ``GROW`` slots (zero blocks) and return the first new one: the clones follow the
        estimators' keyframe spans instead of dropping their measurements as stale."""
        old, add = self.slots, min(GROW, self.max_slots - self.slots)
        n = 3 * (old + add)
        x, p = np.zeros(n), np.zeros((n, n))
        x[:3 * old], p[:3 * old, :3 * old] = self._x, self._p
        self._x, self._p, self.slots = x, p, old + add
        if self.backend == "filterpy":
            self._kf = ExtendedKalmanFilter(dim_x=n, dim_z=3)
        return old

    def _has(self, i: int) -> bool:
        return i in self._slot_of

    def _relative(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact belief of step ``j`` relative to ``i`` from the joint covariance of their clones."""
        a, b = self._slot_of[i], self._slot_of[j]
        sa, sb = slice(3 * a, 3 * a + 3), slice(3 * b, 3 * b + 3)
        h, ha, hb = between_jacobians(self._x[sa], self._x[sb])
        jac, joint = np.empty((3, 6)), np.empty((6, 6))   # the two clones' joint block
        jac[:, :3], jac[:, 3:] = ha, hb
        p = self._p
        joint[:3, :3], joint[:3, 3:], joint[3:, :3], joint[3:, 3:] = p[sa, sa], p[sa, sb], p[sb, sa], p[sb, sb]
        rb = _rb(float(h[2]))
        cov = rb.T @ (jac @ joint @ jac.T) @ rb
        return h, 0.5 * (cov + cov.T) + np.diag([1e-12, 1e-12, 1e-15])

    def _predict(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self._read(self._slot_of[i])

    def _anchor_pose(self, i: int) -> np.ndarray | None:
        if i in self._slot_of:
            return self._x[3 * self._slot_of[i]:3 * self._slot_of[i] + 3].copy()
        h = self._hist.get(i)   # an evicted clone: its last value
        return None if h is None else h[0]

    # ------------------------------------------------------------------ update
    def _point(self, m: Measurement, xl: np.ndarray | None):
        """The measurement model linearised at ``xl`` (IEKF form): ``H``'s two (3, 3) blocks
        there and ``y = z - h(xl) - H (x - xl)``. Default point: the prior, except a fresh
        clone (no measurement yet), placed at ``x_i0 . z`` so the lever arm ``dh/dtheta_i0`` is
        not lost. Returns ``(sa, sb, Ha, Hb, y)``, ``sa``, ``sb`` the two slots' slices."""
        a, b = self._slot_of[m.i0], self._slot_of[m.i1]
        sa, sb = slice(3 * a, 3 * a + 3), slice(3 * b, 3 * b + 3)
        xa, xb = self._x[sa], self._x[sb]
        if xl is not None:
            la, lb = xl[sa], xl[sb]
        else:
            la, lb = xa, (compose1(xa, m.mean) if m.i1 in self._fresh else xb)
        h, ha, hb = between_jacobians(la, lb)
        y = m.mean - h
        y[2] = wrap1(float(y[2]))
        if la is not xa:
            y = y - ha @ _offset(xa, la)
        if lb is not xb:
            y = y - hb @ _offset(xb, lb)
        return sa, sb, ha, hb, y

    @staticmethod
    def _noise(m: Measurement) -> np.ndarray:
        """``R`` (3, 3): the measurement's tangent covariance in the vector parameterisation."""
        c, s = math.cos(float(m.mean[2])), math.sin(float(m.mean[2]))
        (a, b, d), (_, e, f), (_, _, g) = m.covariance.tolist()   # symmetric: its upper triangle
        # Rb C Rb^T for the rotation about z, in scalars (per measurement, twice)
        ca, cb = c * a - s * b, c * b - s * e          # first row of Rb C
        sa, sb = s * a + c * b, s * b + c * e          # second row
        xx, xy, yy = ca * c - cb * s, ca * s + cb * c, sa * s + sb * c
        xt, yt = c * d - s * f, s * d + c * f
        return np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, g]])

    def _linearise(self, m: Measurement, xl: np.ndarray | None = None):
        """:meth:`_point` plus ``R``, ``P H^T`` (n, 3) and ``S^-1``: what an update needs.
        Returns ``((Ha, Hb), y, R, P H^T, S^-1)`` (``H`` is zero outside the two slots)."""
        sa, sb, ha, hb, y = self._point(m, xl)
        r, p = self._noise(m), self._p
        pht = p[:, sa] @ ha.T + p[:, sb] @ hb.T      # P H^T from the two linked column blocks
        sinv = inv3(ha @ pht[sa] + hb @ pht[sb] + r)
        return (sa, sb, ha, hb), y, r, pht, sinv

    def _innovation(self, m: Measurement) -> float:
        """Normalised innovation squared ``y^T S^-1 y``, ``S = H P H^T + R`` (joint P: exact;
        inf when ``S`` is not positive definite). A test needs only the (6, 6) block of the
        two linked slots, not ``P H^T``: every measurement of a step is tested before any is
        fused, and what is fused is another value (the chained claim), linearised again."""
        sa, sb, ha, hb, y = self._point(m, None)
        p = self._p
        pa = p[sa, sa] @ ha.T + p[sa, sb] @ hb.T   # the two slots' rows of P H^T
        pb = p[sb, sa] @ ha.T + p[sb, sb] @ hb.T
        return mahalanobis3(y, ha @ pa + hb @ pb + self._noise(m))

    def _add(self, m: Measurement) -> bool:
        """Fuse ``m``; False (counted as a solver refusal, the state untouched) when its
        innovation covariance is not positive definite."""
        try:
            lin = self._linearise(m)
            for _ in range(self.iterations - 1):   # further Gauss-Newton steps on the mean
                _, y, _, pht, sinv = lin
                lin = self._linearise(m, self._x + pht @ (sinv @ y))
            lower = chol3(lin[4]) if self.backend == "numpy" else None
        except np.linalg.LinAlgError:
            return False
        jac, y, r, pht, sinv = lin
        if lower is None:
            self._update_filterpy(m, jac, y, r, pht, sinv)
        else:
            self._update_numpy(y, pht, sinv, lower)
        t = self._x[2::3]
        self._x[2::3] = (t + math.pi) % (2.0 * math.pi) - math.pi
        self._fresh.discard(m.i1)
        if m.i1 - m.i0 < self._slots0:
            self._recent = max(self._recent, m.i1 - m.i0)
        return True

    def _update_numpy(self, y, pht, sinv, lower) -> None:
        """``x += K y``, ``P -= K S K^T`` with the optimal gain ``K = P H^T S^-1`` (the value the
        Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` has at that gain; the filterpy
        back-end computes the Joseph form itself and ``tests/test_trackers.py`` checks both
        agree). ``K S K^T = U U^T`` with ``U = P H^T L``, ``S^-1 = L L^T`` (``lower``): one in-place rank-3
        update, exactly symmetric (BLAS forms ``U U^T`` as one triangle): one (n, n) product
        and one in-place pass, where the Joseph form took three products and six temporaries."""
        self._x += pht @ (sinv @ y)
        u = pht @ lower
        self._p -= u @ u.T

    def _update_filterpy(self, m: Measurement, jac, y, r, pht, sinv) -> None:
        kf, n = self._kf, len(self._x)
        h = m.mean - y   # the effective prediction (h(x) itself when linearised at the prior)
        (sa, sb, ha, hb), big = jac, np.zeros((3, n))
        big[:, sa], big[:, sb] = ha, hb

        def residual(z, hx):
            d = (z - hx).ravel()
            d[2] = wrap_angle(d[2])
            return d.reshape(-1, 1)

        kf.x, kf.P = self._x.reshape(-1, 1), self._p
        kf.update(m.mean.reshape(-1, 1), lambda x: big, lambda x: h.reshape(-1, 1), R=r,
                  residual=residual)
        self._x, self._p = kf.x.ravel().copy(), 0.5 * (kf.P + kf.P.T)

    # ------------------------------------------------------------------ output
    def _current(self, index: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Estimate at ``index``: from its slot (fixed-lag smoothed by later measurements) or,
        once evicted, the last value it had."""
        i = self._check_index(index)
        return self._read(self._slot_of[i]) if i in self._slot_of else self._tangent(*self._hist[i])

    def _smooth(self) -> tuple[np.ndarray, np.ndarray]:
        """A filter has no full smoother: the latest value per step (clones are smoothed)."""
        est = [self._current(i) for i in range(self._first, self._index + 1)]
        return np.stack([p for p, _ in est]), np.stack([c for _, c in est])
