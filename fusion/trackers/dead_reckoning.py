"""Dead reckoning: plain composition of one measurement chain (the baseline every tracker must beat).

``dp_j = dp_i . z`` for each accepted measurement ``z`` from step ``i`` to ``j`` beyond the chain
end, with first-order covariance propagation in the tangent of the new pose:
``P_j = Ad(inv(z)) P_i Ad(inv(z))^T + R_z``. ``i`` is the chain end (odometry) or an earlier step
the chain already holds (a keyframe estimator's reference; ``dp_i`` is then its stored value).
Only one source is used (``source``, or the first source seen); measurements of other sources or
ending at or before the chain end are counted as stale (dead reckoning cannot fuse them). Steps not reached by the chain hold the last pose with the covariance grown
by the process noise (missing frames grow the covariance).
"""

from __future__ import annotations

from bisect import bisect_right

import numpy as np

from fusion.trackers.base import (
    DEFAULT_PROCESS_SIGMA,
    BaseTracker,
    adjoint_inv1,
    compose1,
)
from fusion.types import Measurement, PoseEstimate


class DeadReckoning(BaseTracker):
    """Composition of one chain; ``source=None`` locks onto the first measurement's source."""

    name = "dead_reckoning"

    def __init__(self, *, source: str | None = None,
                 process_sigma: tuple[float, float, float] = DEFAULT_PROCESS_SIGMA) -> None:
        super().__init__(process_sigma=process_sigma, gate_chi2=None)
        self.source = source

    def _start(self, prior: PoseEstimate) -> None:
        self._locked = self.source
        self._end = self._index
        self._poses = {self._index: (prior.pose.copy(), np.array(prior.covariance))}
        self._keys = [self._index]  # chain nodes, increasing

    def _advance_one(self, i: int, stamp: float) -> None:
        pass  # steps beyond the chain end are answered from the end plus process noise

    def _has(self, i: int) -> bool:
        return self._first <= i <= self._index

    def _predict(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if i <= self._end:
            last = self._keys[bisect_right(self._keys, i) - 1]
            pose, cov = self._poses[last]
            return pose, cov + self.q * (i - last)
        pose, cov = self._poses[self._end]
        return pose, cov + self.q * (i - self._end)

    def add(self, *, measurement: Measurement) -> bool:
        m = measurement
        if self._index >= 0 and m.i1 <= self._index and (
                m.i1 <= self._end or m.i0 < self._first or (self._locked or m.source) != m.source):
            self.health.reject("stale")
            return False
        return super().add(measurement=m)

    def _add(self, m: Measurement) -> bool:
        self._locked = self._locked or m.source
        pose, cov = self._predict(m.i0)
        ad = adjoint_inv1(m.mean)
        new_cov = ad @ cov @ ad.T + m.covariance
        self._poses[m.i1] = (compose1(pose, m.mean), 0.5 * (new_cov + new_cov.T))
        self._end = m.i1
        self._keys.append(m.i1)
        return True

    def _current(self, index: int | None) -> tuple[np.ndarray, np.ndarray]:
        return self._predict(self._check_index(index))

    def _smooth(self) -> tuple[np.ndarray, np.ndarray]:
        """Dead reckoning has no smoother: the per-step chain values."""
        idx = range(self._first, self._index + 1)
        preds = [self._predict(i) for i in idx]
        return np.stack([p for p, _ in preds]), np.stack([c for _, c in preds])
