"""Batched SE(2) on numpy arrays.

A pose is a vector ``(x, y, theta)`` in mm, mm, rad; every function accepts arrays of shape
``(..., 3)`` and broadcasts over the leading axes. Angles returned are wrapped into (-pi, pi].

Conventions follow ``gtsam.Pose2``: ``compose(a, b) = a * b`` applies ``b`` in the frame of
``a``; ``between(a, b) = inv(a) * b``; ``log`` / ``exp`` use the tangent ordering
``(v_x, v_y, omega)`` and the exact SE(2) V-matrix (not the first-order approximation).
"""

from __future__ import annotations

import math

import numpy as np

_SMALL = 1e-9
_TWO_PI = 2.0 * math.pi


def _as_pose(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"expected poses of shape (..., 3), got {p.shape}")
    return p


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles (rad, any shape) into (-pi, pi]."""
    theta = np.asarray(theta, dtype=np.float64)
    wrapped = np.mod(theta + np.pi, 2.0 * np.pi) - np.pi  # in [-pi, pi)
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def _wrap(theta: float) -> float:
    """:func:`wrap_angle` of one float, in the same operations (Python's float ``%`` is
    numpy's ``mod``: fmod, then the divisor's sign), so the result is the same bit for bit."""
    wrapped = (theta + math.pi) % _TWO_PI - math.pi
    return wrapped + _TWO_PI if wrapped <= -math.pi else wrapped


def _single(p) -> bool:
    """Whether ``p`` is one float64 pose (3,): the trackers' and estimators' usual case, where
    numpy's per-call overhead is most of the cost and plain floats give the same bits."""
    return type(p) is np.ndarray and p.shape == (3,) and p.dtype == np.float64


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity poses, shape ``shape + (3,)``."""
    return np.zeros(tuple(shape) + (3,), dtype=np.float64)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a * b`` for poses ``(..., 3)``; broadcasts."""
    if _single(a) and _single(b):
        ax, ay, at = a.tolist()
        bx, by, bt = b.tolist()
        c, s = math.cos(at), math.sin(at)
        return np.array([ax + c * bx - s * by, ay + s * bx + c * by, _wrap(at + bt)])
    a, b = _as_pose(a), _as_pose(b)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: np.ndarray) -> np.ndarray:
    """``inv(a)`` for poses ``(..., 3)``."""
    if _single(a):
        ax, ay, at = a.tolist()
        c, s = math.cos(at), math.sin(at)
        return np.array([-(c * ax + s * ay), -(-s * ax + c * ay), _wrap(-at)])
    a = _as_pose(a)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``inv(a) * b``: the pose of ``b`` seen from ``a``."""
    return compose(inverse(a), b)


def _v_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin(t)/t and (1 - cos t)/t with a Taylor series near zero."""
    small = np.abs(theta) < 1e-5
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, theta / 2.0 - theta**3 / 24.0, (1.0 - np.cos(safe)) / safe)
    return a, b


def exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map from tangent ``(v_x, v_y, omega)`` ``(..., 3)`` to poses."""
    xi = _as_pose(xi)
    a, b = _v_coeffs(xi[..., 2])
    x = a * xi[..., 0] - b * xi[..., 1]
    y = b * xi[..., 0] + a * xi[..., 1]
    return np.stack([x, y, wrap_angle(xi[..., 2])], axis=-1)


def log(p: np.ndarray) -> np.ndarray:
    """Logarithm map, inverse of :func:`exp` for angles in (-pi, pi]."""
    p = _as_pose(p)
    theta = wrap_angle(p[..., 2])
    a, b = _v_coeffs(theta)
    det = a * a + b * b  # V is a scaled rotation, so its inverse is V^T / det
    vx = (a * p[..., 0] + b * p[..., 1]) / det
    vy = (-b * p[..., 0] + a * p[..., 1]) / det
    return np.stack([vx, vy, theta], axis=-1)


def to_matrix(p: np.ndarray) -> np.ndarray:
    """Homogeneous matrices ``(..., 3, 3)`` from poses ``(..., 3)``."""
    p = _as_pose(p)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    m = np.zeros(p.shape[:-1] + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, p[..., 0]
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, p[..., 1]
    m[..., 2, 2] = 1.0
    return m


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Poses ``(..., 3)`` from homogeneous matrices ``(..., 3, 3)``."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"expected matrices of shape (..., 3, 3), got {m.shape}")
    theta = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([m[..., 0, 2], m[..., 1, 2], wrap_angle(theta)], axis=-1)


def adjoint(p: np.ndarray) -> np.ndarray:
    """Adjoint ``(..., 3, 3)`` in gtsam's tangent ordering.

    Moves a tangent vector (and so a covariance, ``Ad P Ad^T``) from the frame of ``p`` into
    the frame that ``p`` is expressed in: ``p * exp(xi) = exp(Ad(p) xi) * p``.
    """
    if _single(p):
        x, y, t = p.tolist()
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, y], [s, c, -x], [0.0, 0.0, 1.0]])
    p = _as_pose(p)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    ad = np.zeros(p.shape[:-1] + (3, 3))
    ad[..., 0, 0], ad[..., 0, 1], ad[..., 0, 2] = c, -s, p[..., 1]
    ad[..., 1, 0], ad[..., 1, 1], ad[..., 1, 2] = s, c, -p[..., 0]
    ad[..., 2, 2] = 1.0
    return ad


def cumulative_compose(deltas: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Chain relative poses ``(T, 3)`` into ``(T + 1, 3)`` poses starting at ``start``."""
    deltas = _as_pose(deltas)
    out = np.empty((deltas.shape[0] + 1, 3))
    out[0] = identity() if start is None else _as_pose(start)
    for i, d in enumerate(deltas):
        out[i + 1] = compose(out[i], d)
    return out
