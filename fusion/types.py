"""Frozen value types that flow between estimators, trackers and the evaluation."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from fusion.pose1 import wrap1_closed


def _vector3(name: str, value: Any) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,) (x mm, y mm, theta rad), got {arr.shape}")
    x, y, theta = arr.tolist()   # scalar checks: every measurement and estimate passes here
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    arr[2] = wrap1_closed(theta)
    arr.setflags(write=False)
    return arr


def check_covariance(name: str, value: Any, *, rtol: float = 1e-8) -> np.ndarray:
    """Return ``value`` as a read-only symmetric positive-definite (3, 3) float64 array.

    Raises ``ValueError`` naming ``name`` if it is not finite, not symmetric or not SPD.
    """
    cov = np.array(value, dtype=np.float64)
    if cov.shape != (3, 3):
        raise ValueError(f"{name}: expected a (3, 3) covariance, got shape {cov.shape}")
    # scalar checks on the nine entries (numpy's allclose and cholesky cost ~50 us on a 3x3,
    # and every measurement of every step passes here, docs/speed.md)
    (a, b, c), (d, e, f), (g, h, i) = cov.tolist()
    if not all(math.isfinite(v) for v in (a, b, c, d, e, f, g, h, i)):
        raise ValueError(f"{name}: covariance must be finite")
    atol = rtol * max(abs(a), abs(b), abs(c), abs(d), abs(e), abs(f), abs(g), abs(h), abs(i), 1e-300)
    if not all(abs(u - v) <= atol + rtol * min(abs(u), abs(v)) for u, v in ((b, d), (c, g), (f, h))):
        raise ValueError(f"{name}: covariance must be symmetric")
    cov = 0.5 * (cov + cov.T)
    if not _cholesky_ok(cov.tolist()):
        raise ValueError(f"{name}: covariance must be positive definite, eigenvalues "
                         f"{np.linalg.eigvalsh(cov).tolist()}")
    cov.setflags(write=False)
    return cov


def _cholesky_ok(m: list[list[float]]) -> bool:
    """Whether the unblocked Cholesky factorisation of the symmetric 3x3 ``m`` has positive
    pivots (what LAPACK's potrf tests), in scalar arithmetic."""
    p0 = m[0][0]
    if not p0 > 0.0:
        return False
    l10, l20 = m[1][0] / math.sqrt(p0), m[2][0] / math.sqrt(p0)
    p1 = m[1][1] - l10 * l10
    if not p1 > 0.0:
        return False
    l21 = (m[2][1] - l20 * l10) / math.sqrt(p1)
    return m[2][2] - l20 * l20 - l21 * l21 > 0.0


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


def derived(m: Measurement, *, covariance: np.ndarray, extras: Mapping[str, float] | None = None
            ) -> Measurement:
    """``m`` with another (3, 3) covariance and extras, without ``__post_init__``'s checks (about
    30 us): only for a value derived from a checked measurement by operations that keep it
    valid, e.g. a congruence by a positive diagonal plus a PSD term (the robust step's test
    claims, :func:`fusion.consistency.first_hop`). ``covariance`` is made read-only."""
    out = object.__new__(Measurement)
    covariance.setflags(write=False)
    for name, value in (("mean", m.mean), ("covariance", covariance), ("i0", m.i0), ("i1", m.i1),
                        ("t0", m.t0), ("t1", m.t1), ("source", m.source),
                        ("extras", dict(m.extras if extras is None else extras)), ("health", m.health)):
        object.__setattr__(out, name, value)
    return out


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
