"""Reference bookkeeping shared by the classical estimators: previous frame or keyframe.

Every classical estimator observes the rigid motion ``M`` of the object *in the hand frame*
between its reference step ``k`` and the current step ``t`` (hand points move as
``x_t = M x_k``). The ground-truth convention (``fusion.frames.pose_changes``) wants
``between(gt[k], gt[t]) = gt[k]^-1 . M . gt[k]`` instead (the motion seen from the object at
``k``), so the chain keeps its own estimate of ``gt[k]`` and conjugates. Chaining the returned
means from 0 reproduces ``M . gt[k]``, the left composition the sensor actually observes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

import numpy as np

from fusion import se2
from fusion.types import Measurement

Reference = Literal["previous", "keyframe"]
#: std (mm, mm, rad) of a measurement that carries no information (a lost or blind step, or one
#: withheld by its calibration): 1 m / 3 rad, uninformative for any in-hand motion
LOST_STD = (1000.0, 1000.0, 3.0)


@dataclass(frozen=True)
class Observation:
    """What one alignment found: the hand-frame motion ``motion`` (3,) from the reference to
    now, its (3, 3) left-tangent covariance, whether it can be trusted (``ok``), the fraction of
    the reference's evidence still overlapping (``overlap``, 0..1) and scalars for ``extras``."""

    motion: np.ndarray
    covariance: np.ndarray
    ok: bool
    overlap: float
    extras: Mapping[str, float]


class ReferenceChain:
    """Holds the reference step, its estimated pose change and the renewal policy.

    ``reference="previous"``: the reference moves to every frame. ``"keyframe"``: it stays
    until ``overlap < min_overlap``, the rotation since the keyframe exceeds ``max_rotation``
    (rad; local trackers such as LK bias large rotations) or the observation is not ``ok``;
    then the current frame, whose pose is the last chained estimate, becomes the keyframe.
    """

    def __init__(self, *, source: str, reference: Reference, min_overlap: float,
                 lost_std: Sequence[float], max_rotation: float = np.inf):
        if reference not in ("previous", "keyframe"):
            raise ValueError(f"reference: expected 'previous' or 'keyframe', got {reference!r}")
        self.source = source
        self.reference = reference
        self.min_overlap = float(min_overlap)
        self.max_rotation = float(max_rotation)
        self.lost_cov = np.diag(np.square(np.asarray(lost_std, dtype=np.float64)))
        self.ref_index, self.ref_stamp = 0, 0.0
        self.ref_pose = np.zeros(3)
        self.pose = np.zeros(3)

    def reset(self, *, index: int, stamp: float) -> None:
        self.ref_index, self.ref_stamp = int(index), float(stamp)
        self.ref_pose = np.zeros(3)
        self.pose = np.zeros(3)
        self.prev_index, self.prev_stamp = self.ref_index, self.ref_stamp

    def can_fall_back(self) -> bool:
        """Whether the previous frame differs from the keyframe (a second chance exists)."""
        return self.prev_index != self.ref_index

    def fall_back(self) -> None:
        """Make the previous frame (its pose: the last chained estimate) the reference: a
        keyframe lost to fast motion is retried frame-to-frame before giving up."""
        self.ref_index, self.ref_stamp, self.ref_pose = self.prev_index, self.prev_stamp, self.pose

    def observe(self, current, *, observe, set_reference, previous) -> Observation:
        """``observe(current)`` against the reference; when that fails and the previous frame
        differs from the keyframe, fall back to it (``set_reference(previous)``) and retry once."""
        obs = observe(current)
        if not obs.ok and self.can_fall_back():
            self.fall_back()
            set_reference(previous)
            obs = observe(current)
        return obs

    def renewal_due(self, obs: Observation) -> bool:
        """Whether this observation would renew the reference (see the class docstring)."""
        return (self.reference == "previous" or not obs.ok or obs.overlap < self.min_overlap
                or abs(float(obs.motion[2])) > self.max_rotation)

    def use(self, *, index: int, stamp: float, pose: np.ndarray) -> None:
        """Make an earlier step with a known pose (e.g. the contact frame) the reference."""
        self.ref_index, self.ref_stamp, self.ref_pose = int(index), float(stamp), np.asarray(pose, float)

    def state(self) -> tuple:
        return self.ref_index, self.ref_stamp, self.ref_pose

    def measurement(self, obs: Observation, *, index: int, stamp: float,
                    health: tuple[str, ...] = (), hold: bool = False,
                    extras: dict | None = None) -> Measurement:
        """The measurement from the reference to ``index``; then renew the reference if due.

        ``health``: flags for :attr:`Measurement.health`. ``hold``: a frame without information
        (noise, blackout, frozen) must not become the reference: the keyframe is kept, so the
        next good frame is measured against it. Returns ``renew`` through :attr:`renewed` so
        the estimator re-captures its reference. ``extras``: more entries for
        :attr:`Measurement.extras` (after the observation's; one Measurement built, not two)."""
        motion = obs.motion if obs.ok else np.zeros(3)
        cov_left = obs.covariance if obs.ok else self.lost_cov
        mean = se2.compose(se2.compose(se2.inverse(self.ref_pose), motion), self.ref_pose)
        # M = exp(xi) M_hat  =>  m = m_hat exp(Ad(inv(M_hat . gt_k)) xi)   (right tangent)
        jac = se2.adjoint(se2.inverse(se2.compose(motion, self.ref_pose)))
        cov = jac @ cov_left @ jac.T
        extras = {**obs.extras, "health_ok": float(obs.ok), "overlap": float(obs.overlap),
                  "keyframe": float(self.ref_index), **(extras or {})}
        meas = Measurement(mean=mean, covariance=0.5 * (cov + cov.T), i0=self.ref_index,
                           i1=index, t0=self.ref_stamp, t1=stamp, source=self.source,
                           extras=extras, health=tuple(health))
        if hold:
            self.renewed = False
            return meas
        self.pose = se2.compose(self.ref_pose, meas.mean)
        self.prev_index, self.prev_stamp = int(index), float(stamp)
        self.renewed = self.renewal_due(obs)
        if self.renewed:
            self.ref_index, self.ref_stamp, self.ref_pose = int(index), float(stamp), self.pose
        return meas

    renewed: bool = False
