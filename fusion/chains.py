"""Each source's own motion since contact, and a test of those chains against each other.

The robust step (:mod:`fusion.trackers.robust_step`) tests the measurements that end at one
step over their *common* span, the shortest one. A source that drifts slowly (0.1 mm a step,
its covariance unchanged: the fault matrix's ``drift_tactile_slip``) stays inside that test
whenever the other inputs over the short span are wide (optical flow's chained covariance),
and once the one input that would have caught it is down-weighted for a glitch of its own, the
drifting source regains full weight and the track follows it: on one demo grasp the motion
since contact was 6.5 mm off with a claimed 0.2 mm.

Here every source composes its own measurements into its own motion since contact (its keyframe
chain; the chained-error and scale terms the tracker added are in each measurement's
covariance, so the chain claims what a single-source track of it would), and the chains that
reach one step are tested pairwise (chi-square, both covariances). A drift grows in its chain
and is found by the consensus of the others once it leaves their chains' covariance.

Pure state on single SE(2) poses (mm, mm, rad; tangent covariances, gtsam order).
"""

from __future__ import annotations

import numpy as np

from fusion.pose1 import between1, between_covariance, compose1, relative_from_marginals

#: a chain is a voter only while every axis's std stays below this (mm, mm, rad): a chain that
#: took in a wide step can no longer tell anything apart, and agreeing with everyone it would
#: make majorities out of nothing
VOTER_STD = (20.0, 20.0, 0.5)
#: (mm, mm, rad) added to a motion between two chain values: no source claims better than
#: 0.01 mm / 0.006 deg over a probation
SINCE_FLOOR_STD = (0.01, 0.01, 1e-4)
KEEP_STEPS = 1024   # chain values kept per source (older keyframes re-seed from the track)


class SourceChains:
    """``{source: {step: (pose (3,), covariance (3, 3))}}``: each source's motion since the
    tracker's first step, extended by its informative measurements."""

    def __init__(self, *, first: int) -> None:
        self.first = int(first)
        self._chains: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {}

    def base(self, source: str, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The chain of ``source`` at step ``i`` (identity at the first step; None if unknown)."""
        if i == self.first:
            return np.zeros(3), np.zeros((3, 3))
        return self._chains.get(source, {}).get(i)

    def seed(self, source: str, i: int, pose: np.ndarray, cov: np.ndarray) -> None:
        """Start ``source``'s chain at step ``i`` (after a gap: its anchor has no chain value)."""
        self._record(source, i, np.asarray(pose, np.float64), np.asarray(cov, np.float64))

    def since(self, source: str, i: int, j: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``source``'s motion from step ``i`` to ``j`` along its chain and its covariance, the
        chain covariances' difference ``C_j - Ad C_i Ad^T`` (exact for independent hops),
        clipped PSD, plus :data:`SINCE_FLOOR_STD` (two values of one keyframe's span share
        its error, and their difference can vanish); None when either value is unknown."""
        a, b = self.base(source, i), self.base(source, j)
        if a is None or b is None:
            return None
        rel, cov = relative_from_marginals(a[0], a[1], b[0], b[1])
        return rel, cov + np.diag(np.square(SINCE_FLOOR_STD))

    def reseed(self, source: str, i0: int, i1: int, z: np.ndarray, pose: np.ndarray) -> None:
        """Move ``source``'s chain so that it reaches ``pose`` at ``i1`` through ``z`` (``i0 ->
        i1``, the measurement that extended it there), each covariance kept: the anchor's value
        is what its later measurements from ``i0`` compose onto."""
        own = self._chains.get(source, {})
        pose = np.asarray(pose, np.float64)
        if i1 in own:
            own[i1] = (pose, own[i1][1])
        if i0 in own:
            own[i0] = (anchor_reaching(pose, z), own[i0][1])

    def extend(self, source: str, i0: int, i1: int, z: np.ndarray, r: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray] | None:
        """The chain at ``i1`` through the measurement ``z`` (``i0 -> i1``, covariance ``r``),
        recorded; None when the chain at ``i0`` is unknown. When a source reaches ``i1`` twice
        (two measurements ending there), the more precise chain is kept."""
        b = self.base(source, i0)
        if b is None:
            return None
        cov = between_covariance(z, b[1], r)   # b . exp(e) . z = b . z . exp(Ad(inv z) e)
        old = self._chains.get(source, {}).get(i1)
        if old is not None and old[1][0, 0] + old[1][1, 1] <= cov[0, 0] + cov[1, 1]:
            return old
        value = (compose1(b[0], z), 0.5 * (cov + cov.T))
        self._record(source, i1, *value)
        return value

    def _record(self, source: str, i: int, pose: np.ndarray, cov: np.ndarray) -> None:
        own = self._chains.setdefault(source, {})
        own[i] = (pose, cov)
        if len(own) > 2 * KEEP_STEPS:   # drop the oldest half (a seed may come in late)
            for k in sorted(own)[:KEEP_STEPS]:
                del own[k]


def anchor_reaching(pose: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The anchor value (3,) from which the motion ``z`` reaches ``pose``: ``pose . inv(z)``."""
    return compose1(np.asarray(pose, np.float64), between1(z, np.zeros(3)))


def voter(cov: np.ndarray) -> bool:
    """Whether a chain's covariance is narrow enough to vote (:data:`VOTER_STD`)."""
    (a, _, _), (_, b, _), (_, _, c) = cov.tolist()   # scalar: runs for every measurement
    return a < VOTER_STD[0] ** 2 and b < VOTER_STD[1] ** 2 and c < VOTER_STD[2] ** 2
