"""Single-pose SE(2) on Python floats: the per-step hot path of the trackers.

:mod:`fusion.se2` is batched numpy and costs ~10 us per call on one pose; these take (3,) float64
poses (mm, mm, rad) and are cross-checked against :mod:`fusion.se2` in tests/test_trackers.py.
Covariances are (3, 3) in the tangent of the pose (gtsam order).
"""

from __future__ import annotations

import math

import numpy as np


def wrap1(t: float) -> float:
    """Wrap into [-pi, pi) (the trackers' residuals)."""
    return (t + math.pi) % (2.0 * math.pi) - math.pi


def wrap1_closed(t: float) -> float:
    """Wrap into (-pi, pi], as :func:`fusion.se2.wrap_angle` does (poses of the value types;
    Python's float modulo takes the divisor's sign, as ``np.mod`` does)."""
    w = wrap1(t)
    return w + 2.0 * math.pi if w <= -math.pi else w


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


def relative_from_marginals(p0: np.ndarray, c0: np.ndarray, p1: np.ndarray, c1: np.ndarray, *,
                            floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``inv(p0) . p1`` and its covariance from two correlated estimates along one chain: the
    difference ``C1 - Ad C0 Ad^T`` (exact for independent increments), its eigenvalues raised
    to ``floor`` (tangent of the result)."""
    rel = between1(p0, p1)
    ad = adjoint_inv1(rel)
    d = c1 - ad @ c0 @ ad.T
    w, v = np.linalg.eigh(0.5 * (d + d.T))
    return rel, (v * np.maximum(w, floor)) @ v.T


def mahalanobis3(r: np.ndarray, s: np.ndarray) -> float:
    """``r^T s^-1 r`` for a (3,) residual and an SPD (3, 3) ``s`` by cofactors (no LAPACK call
    on the hot path); inf when ``s`` is not positive definite."""
    (a, b, c), (d, e, f), (g, h, i) = s.tolist()
    x, y, z = r.tolist()
    c00, c01, c02 = e * i - f * h, c * h - b * i, b * f - c * e
    c10, c11, c12 = f * g - d * i, a * i - c * g, c * d - a * f
    c20, c21, c22 = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * c00 + b * c10 + c * c20
    if not det > 0.0:
        return math.inf
    q = (x * (c00 * x + c01 * y + c02 * z) + y * (c10 * x + c11 * y + c12 * z)
         + z * (c20 * x + c21 * y + c22 * z)) / det
    return q if q >= 0.0 else math.inf


def inv3(s: np.ndarray) -> np.ndarray:
    """Inverse of an SPD 3x3 matrix by cofactors (no LAPACK call overhead on the hot path;
    exactly symmetric for an exactly symmetric ``s``); ``LinAlgError`` unless the determinant is
    positive."""
    (a, b, c), (d, e, f), (g, h, i) = s.tolist()
    co = [[e * i - f * h, c * h - b * i, b * f - c * e],
          [f * g - d * i, a * i - c * g, c * d - a * f],
          [d * h - e * g, b * g - a * h, a * e - b * d]]
    det = a * co[0][0] + b * co[1][0] + c * co[2][0]
    if not det > 0.0:  # SPD: anything else means a broken covariance
        raise np.linalg.LinAlgError("3x3 covariance is not positive definite")
    return np.array(co) / det


def eigenvalues_above_one(a: np.ndarray) -> bool:
    """Whether every eigenvalue of the symmetric 3x3 ``a`` exceeds 1 (Sylvester's criterion on
    ``a - I``: all leading principal minors positive, each by a margin of 1e-6 of the product
    of its diagonal so that rounding cannot flip a sign; a nearly singular ``a - I`` fails and
    takes the exact path)."""
    m00, m11, m22 = a[0, 0] - 1.0, a[1, 1] - 1.0, a[2, 2] - 1.0
    m01, m02, m12 = a[0, 1], a[0, 2], a[1, 2]
    minor2 = m00 * m11 - m01 * m01
    det = m00 * (m11 * m22 - m12 * m12) - m01 * (m01 * m22 - m12 * m02) + m02 * (m01 * m12 - m11 * m02)
    return bool(m00 > 0.0 and m11 > 0.0 and m22 > 0.0 and minor2 > 1e-6 * m00 * m11
                and det > 1e-6 * m00 * m11 * m22)
