"""Planar geometry shared by the classical estimators: pixel -> hand mapping, rigid fits and the
covariances that come from their own evidence.

Conventions: a rigid motion ``M = (x, y, theta)`` (mm, mm, rad) maps hand-frame points
``q = R(theta) p + (x, y)``. Covariances of a fitted ``M`` are in the *left* tangent space
(``M_true = exp(xi) . M``), which is what a linearised point fit gives directly; the
:class:`estimators.keyframe.ReferenceChain` turns them into measurement covariances.
"""

from __future__ import annotations

from typing import Any, Sequence

import cv2
import numpy as np

from estimators.errors import EstimatorError


def affine_2x3(name: str, value: Any) -> np.ndarray:
    """``value`` as a (2, 3) float64 invertible affine ``hand (x, y) mm = A @ (u, v, 1)``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (2, 3) or not np.all(np.isfinite(arr)):
        raise EstimatorError(f"{name}: expected a finite 2x3 affine [[a, b, c], [d, e, f]], "
                             f"got shape {arr.shape}")
    if abs(np.linalg.det(arr[:, :2])) < 1e-12:
        raise EstimatorError(f"{name}: the 2x2 part of the affine is singular")
    return arr


def sensor_field(sensor: dict, key: str, where: str) -> Any:
    """``sensor[key]`` or an :class:`EstimatorError` naming the schema path."""
    if key not in sensor:
        raise EstimatorError(f"{where}: missing field {key!r} (see meta['sensor'] schema)")
    return sensor[key]


def to_hand(affine: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 2) pixel (u, v) -> (N, 2) hand (x, y) mm through a (2, 3) affine."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return uv @ affine[:, :2].T + affine[:, 2]


def mm_per_px(affine: np.ndarray) -> float:
    """Mean scale of the affine's linear part, mm per pixel."""
    return float(np.sqrt(abs(np.linalg.det(affine[:, :2]))))


def fit_rigid(p: np.ndarray, q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid motion (Kabsch) with ``q ~ R p + t``; (N, 2) points -> (3,) pose."""
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / max(w.sum(), 1e-300)
    pc, qc = w @ p, w @ q
    h = ((p - pc) * w[:, None]).T @ (q - qc)
    theta = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = np.cos(theta), np.sin(theta)
    t = qc - np.array([[c, -s], [s, c]]) @ pc
    return np.array([t[0], t[1], theta])


def apply(motion: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a (3,) rigid motion to (N, 2) points."""
    c, s = np.cos(motion[2]), np.sin(motion[2])
    return p @ np.array([[c, s], [-s, c]]) + motion[:2]


def ransac_rigid(p: np.ndarray, q: np.ndarray, *, threshold: float,
                 iters: int = 200) -> tuple[np.ndarray, np.ndarray] | None:
    """Robust rigid fit of (N, 2) -> (N, 2) points (mm): OpenCV RANSAC on a similarity, then a
    Kabsch refit on its inliers (the scale is dropped: the object is rigid). Returns
    ``(motion (3,), inlier mask (N,) bool)`` or None with fewer than 3 points."""
    if len(p) < 3:
        return None
    _, mask = cv2.estimateAffinePartial2D(p.astype(np.float32), q.astype(np.float32),
                                          method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                          maxIters=iters, confidence=0.995, refineIters=0)
    inl = np.zeros(len(p), bool) if mask is None else mask.ravel().astype(bool)
    if inl.sum() < 3:
        return None
    motion = fit_rigid(p[inl], q[inl])
    inl = np.linalg.norm(apply(motion, p) - q, axis=1) < threshold  # rigid re-selection
    if inl.sum() < 3:
        return None
    return fit_rigid(p[inl], q[inl]), inl


def point_jacobian(x: np.ndarray) -> np.ndarray:
    """d(exp(xi) . x)/d(xi) at xi = 0 for (N, 2) points: (N, 2, 3) (gtsam tangent order)."""
    j = np.zeros((len(x), 2, 3))
    j[:, 0, 0] = j[:, 1, 1] = 1.0
    j[:, 0, 2], j[:, 1, 2] = -x[:, 1], x[:, 0]
    return j


def value_jacobian(g_hand: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 3) ``g^T J(x)``: the change of a sampled value per motion ``xi`` (gtsam order), from
    its (N, 2) gradient per hand mm ``g_hand`` at the (N, 2) hand points ``x`` (mm); the product
    with :func:`point_jacobian` written out (no (N, 2, 3) temporary: it runs every step)."""
    out = np.empty((len(g_hand), 3))
    out[:, :2] = g_hand
    out[:, 2] = g_hand[:, 1] * x[:, 0] - g_hand[:, 0] * x[:, 1]
    return out


def information_covariance(info: np.ndarray, *, max_std: Sequence[float]) -> np.ndarray:
    """Invert a (3, 3) information matrix; directions it does not constrain get at most
    ``max_std`` = (mm, mm, rad) standard deviations (large: "this estimator cannot tell")."""
    prior = np.diag(1.0 / np.square(np.asarray(max_std, dtype=np.float64)))
    cov = np.linalg.inv(info + prior)
    return 0.5 * (cov + cov.T)


def rigid_fit_covariance(q: np.ndarray, residuals: np.ndarray, *, floor_mm: float,
                         max_std: Sequence[float], max_independent: float = np.inf) -> np.ndarray:
    """Covariance (left tangent, mm^2/rad^2) of a rigid fit to (N, 2) matched points ``q``
    (mm, after the motion) with (N, 2) residuals: ``sigma^2 (sum J^T J)^-1`` (Gauss-Newton),
    ``sigma^2`` the residual variance (never below ``floor_mm^2``: quantisation).

    Tracked points share image evidence (overlapping LK windows, one rendering / exposure per
    frame), so their errors are correlated: the information counts at most ``max_independent``
    points' worth."""
    n = len(q)
    dof = max(2 * n - 3, 1)
    sigma2 = max(float(np.sum(residuals**2)) / dof, floor_mm**2)
    j = point_jacobian(q)
    info = np.einsum("nij,nik->jk", j, j) / sigma2 * min(1.0, max_independent / n)
    return information_covariance(info, max_std=max_std)


def image_alignment_covariance(grad: np.ndarray, x_hand: np.ndarray, residual: np.ndarray,
                               lin_inv: np.ndarray, *, floor: float,
                               max_std: Sequence[float]) -> np.ndarray:
    """Covariance of a direct (intensity or depth) alignment: ``sigma^2 (sum g g^T)^-1`` with
    ``g = grad(I)^T L^-1 J(x)`` the change of the sampled value per hand-frame motion.

    grad: (N, 2) image gradient per pixel at the aligned pixels; x_hand: (N, 2) mm;
    residual: (N,) after alignment; lin_inv: (2, 2) pixel-per-mm linear map (inverse of the
    affine's 2x2 part). Flat images have small gradients, hence a large covariance.
    """
    sigma2 = max(float(np.mean(residual**2)) if residual.size else 0.0, floor**2)
    g = value_jacobian(grad @ lin_inv, x_hand)
    info = g.T @ g / sigma2
    return information_covariance(info, max_std=max_std)


def pixel_warp(affine: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """(2, 3) float32 pixel warp ``A^-1 . M . A`` of a hand-frame motion ``M`` (3,)."""
    c, s = np.cos(motion[2]), np.sin(motion[2])
    m = np.array([[c, -s, motion[0]], [s, c, motion[1]], [0, 0, 1]])
    a = np.vstack([affine, [0, 0, 1]])
    return (np.linalg.inv(a) @ m @ a)[:2].astype(np.float32)


def grid_samples(ref: np.ndarray, affine: np.ndarray, step: int):
    """Reference samples for direct alignment: grid pixels (N, 2), their hand mm (N, 2),
    image gradients per pixel (N, 2) and values (N,) of an (H, W) float32 image."""
    h, w = ref.shape
    v, u = np.mgrid[2:h - 2:step, 2:w - 2:step]
    gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    p_px = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    grad = np.stack([gx[v, u].ravel(), gy[v, u].ravel()], axis=1).astype(np.float64)
    return p_px, to_hand(affine, p_px), grad, ref[v, u].ravel().astype(np.float64)


def direct_fit(samples, cur: np.ndarray, warp: np.ndarray, affine: np.ndarray, *,
               floor: float, max_std: Sequence[float], max_independent: float,
               min_std_px: float, fit_gain: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Hand-frame motion (3,) of a pixel ``warp`` (ref -> cur), the covariance of the direct
    alignment that found it, from the residual of ``cur`` warped back onto the reference, and
    the residual's RMS relative to the reference's (1: no better than no alignment).

    Neighbouring pixels share blur and texture, so they count as ``max_independent`` samples;
    interpolation bias bounds the precision from below by ``min_std_px``.
    """
    h, w = cur.shape
    p_px, p_hand, grad, ref_vals = samples
    q_px = p_px @ warp[:, :2].T.astype(np.float64) + warp[:, 2]
    inside = (q_px[:, 0] >= 0) & (q_px[:, 1] >= 0) & (q_px[:, 0] <= w - 1) & (q_px[:, 1] <= h - 1)
    motion = fit_rigid(p_hand, to_hand(affine, q_px))
    back = cv2.warpAffine(cur, warp.astype(np.float32), (w, h),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    sel = slice(None) if inside.all() else inside  # all inside (most steps): views, no gathers
    a, px = ref_vals[sel], p_px[sel]
    b = back.ravel()[px[:, 1].astype(int) * w + px[:, 0].astype(int)].astype(np.float64)
    gain = float(a @ b) / max(float(b @ b), 1e-9) if fit_gain else 1.0
    lin_inv = np.linalg.inv(affine[:, :2])
    cov = image_alignment_covariance(grad[sel], apply(motion, p_hand[sel]), a - gain * b,
                                     lin_inv, floor=floor, max_std=max_std)
    scale = mm_per_px(affine)
    floor_mm = min_std_px * scale
    radius = 0.5 * min(h, w) * scale
    floor_cov = np.diag([floor_mm**2, floor_mm**2, (floor_mm / radius) ** 2])
    rel = float(np.sqrt(np.mean((a - gain * b) ** 2) / max(np.mean((a - a.mean()) ** 2), 1e-12))) \
        if a.size else 1.0
    return motion, cov * max(1.0, int(inside.sum()) / max_independent) + floor_cov, rel


def phase_search(ref: np.ndarray, cur: np.ndarray, *, predicted: float, accept: float,
                 search: float, step: float, half=None) -> np.ndarray:
    """(2, 3) float32 pixel warp ref->cur from phase correlation at half size: first at the
    ``predicted`` rotation (rad); if its peak is below ``accept``, a sweep over rotations
    ``predicted +- search`` by ``step`` (``cur`` rotated back by each angle, phase-correlated
    with ``ref``); the best peak wins. For motions too fast for local (ECC, ICP) refinement.
    ``half``: the float32 ``(cv2.pyrDown(ref), cv2.pyrDown(cur))`` when the caller has them."""
    small_r, small_c = (cv2.pyrDown(ref.astype(np.float32)), cv2.pyrDown(cur.astype(np.float32))) \
        if half is None else half
    h, w = small_r.shape
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    center = ((w - 1) / 2.0, (h - 1) / 2.0)

    def peak(ang: float):
        rot = cv2.getRotationMatrix2D(center, -np.rad2deg(ang), 1.0)  # cv2: degrees, y down
        back = cv2.warpAffine(small_c, rot, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        shift, resp = cv2.phaseCorrelate(small_r, back, win)
        return resp, ang, shift

    best = peak(predicted)
    if best[0] < accept and search > 0:
        sweep = predicted + np.arange(-search, search + 1e-9, step)
        best = max([best] + [peak(a) for a in sweep], key=lambda r: r[0])
    _, ang, (dx, dy) = best
    rot = np.vstack([cv2.getRotationMatrix2D(center, -np.rad2deg(ang), 1.0), [0, 0, 1]])
    warp = rot @ np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]])  # x -> W_a (x + d)
    scale = np.diag([2.0, 2.0, 1.0])
    return (scale @ warp @ np.linalg.inv(scale))[:2].astype(np.float32)


def direct_refine(samples, cur: np.ndarray, motion: np.ndarray, affine: np.ndarray, *,
                  iterations: int = 4, damping: float = 1e-6) -> np.ndarray:
    """Gauss-Newton on ``cur(W(p)) - ref(p)`` over the hand-frame motion (3,), from ``motion``.

    ``samples`` from :func:`grid_samples` on the reference. Used after ICP, whose
    point-to-point optimum on a sampled surface is biased along weakly curved directions.
    """
    p_px, p_hand, _, ref_vals = samples
    gx = cv2.Sobel(cur, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(cur, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    lin_inv = np.linalg.inv(affine[:, :2])
    h, w = cur.shape
    for _ in range(iterations):
        warp = pixel_warp(affine, motion).astype(np.float64)
        q = p_px @ warp[:, :2].T + warp[:, 2]
        inside = (q[:, 0] >= 1) & (q[:, 1] >= 1) & (q[:, 0] <= w - 2) & (q[:, 1] <= h - 2)
        if inside.sum() < 10:
            break
        mx, my = q[inside, 0].astype(np.float32)[None], q[inside, 1].astype(np.float32)[None]
        val, gxs, gys = (cv2.remap(img, mx, my, cv2.INTER_LINEAR)[0].astype(np.float64)
                         for img in (cur, gx, gy))
        r = val - ref_vals[inside]
        jac = np.einsum("ni,ij,njk->nk", np.stack([gxs, gys], 1), lin_inv,
                        point_jacobian(apply(motion, p_hand[inside])))
        hess = jac.T @ jac
        step = -np.linalg.solve(hess + damping * np.trace(hess) * np.eye(3), jac.T @ r)
        motion = _compose_left(step, motion)
        if np.max(np.abs(step)) < 1e-6:
            break
    return motion


def _compose_left(xi: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """``exp(xi) . motion`` for (3,) vectors (small xi: first-order exp is enough)."""
    c, s = np.cos(xi[2]), np.sin(xi[2])
    x, y = motion[0], motion[1]
    return np.array([c * x - s * y + xi[0], s * x + c * y + xi[1], motion[2] + xi[2]])
