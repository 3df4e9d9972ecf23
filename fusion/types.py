"""Frozen value types that flow between estimators, trackers and the evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from fusion.se2 import wrap_angle


def _vector3(name: str, value: Any) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,) (x mm, y mm, theta rad), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    arr[2] = wrap_angle(arr[2])
    arr.setflags(write=False)
    return arr


def check_covariance(name: str, value: Any, *, rtol: float = 1e-8) -> np.ndarray:
    """Return ``value`` as a read-only symmetric positive-definite (3, 3) float64 array.

    Raises ``ValueError`` naming ``name`` if it is not finite, not symmetric or not SPD.
    """
    cov = np.array(value, dtype=np.float64)
    if cov.shape != (3, 3):
        raise ValueError(f"{name}: expected a (3, 3) covariance, got shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"{name}: covariance must be finite")
    scale = max(float(np.max(np.abs(cov))), 1e-300)
    if not np.allclose(cov, cov.T, rtol=rtol, atol=rtol * scale):
        raise ValueError(f"{name}: covariance must be symmetric")
    cov = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name}: covariance must be positive definite, eigenvalues "
                         f"{np.linalg.eigvalsh(cov).tolist()}") from None
    cov.setflags(write=False)
    return cov


@dataclass(frozen=True)
class Measurement:
    """A relative pose change from step ``i0`` to step ``i1`` (``i1 > i0``).

    ``mean``: (3,) float64, the pose of step ``i1`` in the frame of step ``i0`` (mm, mm, rad).
    ``covariance``: (3, 3) float64 in the tangent space of ``mean`` (mm^2, rad^2).
    ``t0`` / ``t1``: stamps in seconds of the two steps. ``source``: estimator name.
    ``extras``: optional scalars such as the gate values ``alpha`` and ``beta``.
    ``health``: named input-quality flags the estimator raised for this span (e.g.
    ``"camera_noise"``, ``"flat_surface"``); a flagged measurement carries a covariance already
    inflated for it, and trackers pass the flags on to ``TrackState.health``.
    """

    mean: np.ndarray
    covariance: np.ndarray
    i0: int
    i1: int
    t0: float
    t1: float
    source: str
    extras: Mapping[str, float] = field(default_factory=dict)
    health: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", _vector3("Measurement.mean", self.mean))
        object.__setattr__(self, "covariance",
                           check_covariance("Measurement.covariance", self.covariance))
        if int(self.i1) <= int(self.i0) or int(self.i0) < 0:
            raise ValueError(f"Measurement span must satisfy 0 <= i0 < i1, got {self.i0} -> {self.i1}")
        if not (np.isfinite(self.t0) and np.isfinite(self.t1)) or self.t1 < self.t0:
            raise ValueError(f"Measurement stamps must be finite with t0 <= t1, got {self.t0}, {self.t1}")
        if not self.source:
            raise ValueError("Measurement.source must name the estimator")
        object.__setattr__(self, "i0", int(self.i0))
        object.__setattr__(self, "i1", int(self.i1))
        object.__setattr__(self, "extras", dict(self.extras))
        object.__setattr__(self, "health", tuple(str(h) for h in self.health))


@dataclass(frozen=True)
class PoseEstimate:
    """A pose (3,) float64 (mm, mm, rad) with its (3, 3) covariance at ``stamp`` seconds."""

    pose: np.ndarray
    covariance: np.ndarray
    stamp: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose", _vector3("PoseEstimate.pose", self.pose))
        object.__setattr__(self, "covariance",
                           check_covariance("PoseEstimate.covariance", self.covariance))
        if not np.isfinite(self.stamp):
            raise ValueError(f"PoseEstimate.stamp must be finite, got {self.stamp}")
        object.__setattr__(self, "stamp", float(self.stamp))
