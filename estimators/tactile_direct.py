"""Direct SE(2) registration of two tactile depth maps: the fast main path of tactile ICP.

KISS-ICP on the gel's relief costs about 7 of the 9 ms of a tactile ICP step, yet its result is
refined on the depth maps anyway (``geo.direct_refine``), and its covariance is the depth maps'
direct-alignment covariance (``geo.direct_fit``). Here the depth maps are aligned directly:

1. Gauss-Newton on ``cur(W(p)) - ref(p)`` from the previous step's motion against the same
   keyframe (in-hand motion is smooth: one step moves the gel by about a pixel, well inside the
   basin of the blurred high-pass depth): inverse-compositional steps (Jacobian once per
   keyframe), then ``polish`` forward steps, which end at the least-squares optimum that
   ``geo.direct_refine`` gives the ICP path;
2. if the depth residual is still high (fast motion, a new keyframe far from the guess; from
   ``retry``, below ``accept``, since a neighbouring minimum ends there too): a global
   restart, rotation from Fourier-Mellin (phase correlation of the log-polar magnitude spectra,
   which do not change with translation; Reddy & Chatterji 1996), translation from phase
   correlation at that rotation, then Gauss-Newton again;
3. the quality signal is the same as ICP's: the depth residual's RMS relative to the relief
   (``residual_ratio``). Below ``accept`` the result is taken; otherwise the caller falls back
   to KISS-ICP. The phase-correlation peak of a restart is reported beside it (``peak``).

Conventions as in :mod:`estimators.geometry`: the motion ``M`` (3,) mm/mm/rad maps reference
hand points to current ones; covariances are (3, 3) in the left tangent space.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np

from estimators import geometry as geo
from fusion import se2


BINS = 360  # angle bins of the polar spectra (1 degree)


@dataclass(frozen=True)
class DirectResult:
    """One direct registration: ``motion`` (3,) ref -> cur, its (3, 3) covariance, the depth
    residual ratio (1: no better than no alignment), the restart's phase-correlation peak (NaN
    without a restart), whether it is trusted (``ok``) and whether a restart was needed."""

    motion: np.ndarray
    covariance: np.ndarray
    residual_ratio: float
    peak: float
    ok: bool
    restarted: bool


class DirectRegistration:
    """Gauss-Newton on depth from a guess, Fourier-Mellin + phase-correlation restart.

    ``affine``: (2, 3) hand-from-pixel map; ``iterations``: inverse-compositional Gauss-Newton
    steps per attempt; ``polish``: forward steps after them (:func:`forward_refine`: the exact
    least-squares optimum, the one the ICP path ends at); ``accept``: residual ratio below which a
    result is trusted; ``restart``: whether the global restart is tried, and ``retry`` (at most
    ``accept``; default ``accept``) the residual ratio from which it is (the better result is
    kept: a result between ``retry`` and ``accept`` may be a neighbouring minimum); ``basin_px``
    and ``basin_ratio``: a restart whose global guess moves no sample more than ``basin_px``
    from a first result of residual ratio below ``basin_ratio`` starts inside that result's
    basin, so its Gauss-Newton would end there again and is skipped (0: always run);
    ``retry_jump``: a first result between ``retry`` and ``accept`` is restarted only on a
    reference's first step or when its residual ratio rose by more than this factor over the
    previous result against the same reference (a lost basin; a ratio that grows smoothly as
    the keyframe ages is the same minimum, tracked), and where the caller asks
    (:meth:`restart_skipped`); ``retry_jump`` 0: restarted on every such step; the remaining
    fields are
    :func:`estimators.geometry.direct_fit`'s."""

    def __init__(self, *, affine: np.ndarray, iterations: int, accept: float, restart: bool,
                 retry: float | None = None, polish: int = 2, basin_px: float = 0.0,
                 basin_ratio: float = 0.0, retry_jump: float = 0.0,
                 floor_mm: float,
                 max_std: Sequence[float], max_independent: float, min_std_px: float):
        self.affine = np.asarray(affine, np.float64)
        self.iterations, self.accept, self.restart = int(iterations), float(accept), bool(restart)
        self.retry = self.accept if retry is None else min(float(retry), self.accept)
        self.polish, self.basin_mm = int(polish), float(basin_px) * geo.mm_per_px(self.affine)
        self.basin_ratio, self.retry_jump = float(basin_ratio), float(retry_jump)
        self._last: tuple[Any, float] | None = None  # (reference samples, last residual ratio)
        self.fit_args: dict[str, Any] = dict(floor=floor_mm, max_std=tuple(max_std),
                                             max_independent=max_independent,
                                             min_std_px=min_std_px, fit_gain=False)

    def register(self, samples, ref: np.ndarray, cur: np.ndarray, *, guess: np.ndarray) -> DirectResult:
        """Align (H, W) float32 depth ``cur`` to ``ref`` (``samples``: ``geo.grid_samples(ref)``)
        from the (3,) motion ``guess``."""
        first = self._refine(samples, self.steepest(samples), cur, np.asarray(guess, np.float64))
        return self._finish(samples, ref, cur, guess, first,
                            restart=self.restart and self._restart_needed(samples, first[2]))

    def restart_skipped(self, samples, ref: np.ndarray, cur: np.ndarray, *, guess: np.ndarray,
                        result: DirectResult) -> DirectResult:
        """``result`` of :meth:`register` (same arguments), which went without the restart
        (:meth:`skipped_restart`), given it: what ``retry_jump`` 0 would have returned, the
        first Gauss-Newton not run again."""
        first = (result.motion, result.covariance, result.residual_ratio)
        return self._finish(samples, ref, cur, guess, first, restart=True)

    def _finish(self, samples, ref, cur, guess, first: tuple, *, restart: bool) -> DirectResult:
        """The restart of a first result (motion, covariance, ratio) where ``restart``; the
        better one kept."""
        motion, cov, rel = first
        peak = float("nan")
        if restart:
            if getattr(self, "_spectrum_of", None) is not ref:  # once per keyframe
                self._spectrum, self._spectrum_of = _polar_spectrum(ref, BINS), ref
            warp, peak = global_warp(ref, cur, predicted=float(guess[2]), ref_spectrum=self._spectrum)
            p_px, p_hand = samples[0], samples[1]
            start = geo.fit_rigid(p_hand, geo.to_hand(self.affine, p_px @ warp[:, :2].T + warp[:, 2]))
            if not self._same_basin(rel, start, motion, p_hand):
                second = self._refine(samples, self.steepest(samples), cur, start)
                if second[2] < rel:
                    motion, cov, rel = second
        self._last = (samples, rel)
        return DirectResult(motion=motion, covariance=cov, residual_ratio=rel, peak=peak,
                            ok=bool(rel < self.accept), restarted=restart)

    def _restart_needed(self, samples, rel: float) -> bool:
        """Whether a first result of residual ratio ``rel`` against the reference ``samples``
        gets the global restart (the rule in the class docstring). On 39 simulated grasps 1147
        of 1203 restarts of first results above ``retry`` ended within 1e-3 mm / rad of the
        first result, most of them on keyframes whose ratio grew a few per cent a step as they
        aged (0.23 -> 0.44 over 20 steps); those that found a better minimum followed a jump
        of the ratio (e.g. 0.43 -> 0.94) or a reference's first step (docs/speed.md)."""
        if rel < self.retry:
            return False
        last = self._last
        if rel >= self.accept or self.retry_jump <= 0 or last is None or last[0] is not samples:
            return True
        return rel > self.retry_jump * last[1]

    def skipped_restart(self, result: DirectResult) -> bool:
        """Whether ``result`` went without the restart that ``retry_jump`` 0 would have tried.
        The caller gives it one (:meth:`restart_skipped`) where the result becomes permanent:
        on a keyframe's last step it anchors every later one, and on a long grasp the rule's
        whole loss came from two such steps (docs/speed.md)."""
        return self.restart and not result.restarted and result.residual_ratio >= self.retry

    def _same_basin(self, rel: float, start: np.ndarray, motion: np.ndarray, p_hand) -> bool:
        """Whether the restart's ``start`` lies in the basin of the first result ``motion``
        (residual ratio ``rel``): then its solve would end there again. On 39 simulated grasps
        (1038 restarts) a start within 1.5 px of a first result below ratio 0.4 ended within
        1e-4 mm / rad of it every time; weaker alignments (ratio 0.44-0.64) have flat
        minima where a start 1 px away ends 0.01-0.05 mm elsewhere, so they are solved."""
        return (self.basin_mm > 0 and rel < self.basin_ratio
                and max_displacement(start, motion, p_hand) <= self.basin_mm)

    def steepest(self, samples) -> np.ndarray:
        """(N, 3) steepest-descent images of the reference samples (cached per reference):
        d ref(exp(xi) x) / d xi = grad_px(ref) . L^-1 . J_point(x)."""
        if getattr(self, "_jac_of", None) is not samples:
            _, p_hand, grad, _ = samples
            lin_inv = np.linalg.inv(self.affine[:, :2])
            self._jac = np.einsum("ni,ij,njk->nk", grad, lin_inv, geo.point_jacobian(p_hand))
            self._jac_of = samples
        return self._jac

    def _refine(self, samples, jac: np.ndarray, cur: np.ndarray, start: np.ndarray):
        motion = inverse_compositional(samples, jac, cur, start, self.affine, iterations=self.iterations)
        if self.polish:  # IC's fixed point (J_ref^T r = 0) is not quite the least-squares one
            motion = forward_refine(samples, cur, motion, self.affine, iterations=self.polish)
        _, cov, rel = geo.direct_fit(samples, cur, geo.pixel_warp(self.affine, motion), self.affine,
                                     **self.fit_args)
        return motion, cov, rel


def max_displacement(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> float:
    """Largest distance (mm) between where the (3,) motions ``a`` and ``b`` take any point of
    the bounding box of the (N, 2) hand ``points`` (mm): the difference of two rigid motions
    is affine in the point and its norm convex, so the maximum is at a corner of the box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]]])
    return float(np.max(np.linalg.norm(geo.apply(a, corners) - geo.apply(b, corners), axis=1)))


def inverse_compositional(samples, jac: np.ndarray, cur: np.ndarray, motion: np.ndarray,
                          affine: np.ndarray, *, iterations: int, tol: float = 1e-5) -> np.ndarray:
    """Gauss-Newton on ``sum_p [cur(M x_p) - ref(exp(xi) x_p)]^2`` (Baker & Matthews 2004,
    inverse compositional): the Jacobian ``jac`` (N, 3) lives on the reference and is computed
    once per keyframe, so an iteration is one bilinear lookup of ``cur`` at N points and a 3x3
    solve; the update is ``M <- M . exp(xi)^-1``. ``samples``: ``geo.grid_samples(ref)``;
    ``cur``: (H, W) float32; ``motion``: (3,) start, mm/mm/rad; ``tol``: stop when every
    component of the step is below it (mm, rad). Returns the (3,) motion.

    Samples that the motion takes off ``cur`` drop out: the full Hessian is computed once and
    the few outside samples' share subtracted, their residual set to 0 (no (N, 3) copies per
    iteration: in-hand motion takes some border samples out on most steps)."""
    p_px, _, _, ref_vals = samples
    h, w = cur.shape
    a = np.vstack([affine, [0.0, 0.0, 1.0]])
    a_inv = np.linalg.inv(a)
    m = se2.to_matrix(np.asarray(motion, np.float64))
    hess_all = jac.T @ jac
    for _ in range(iterations):
        warp = a_inv @ m @ a
        q = p_px @ warp[:2, :2].T + warp[:2, 2]
        out = (q[:, 0] < 0) | (q[:, 1] < 0) | (q[:, 0] > w - 1) | (q[:, 1] > h - 1)
        n_out = int(np.count_nonzero(out))
        if len(q) - n_out < 10:
            break
        qi = q.astype(np.float32)
        r = cv2.remap(cur, qi[None, :, 0], qi[None, :, 1], cv2.INTER_LINEAR)[0] - ref_vals
        hess = hess_all
        if n_out:
            j_out = jac[out]
            hess, r[out] = hess_all - j_out.T @ j_out, 0.0
        xi = _solve3(hess, jac.T @ r)
        m = m @ _exp_matrix(-xi)
        if max(abs(xi[0]), abs(xi[1]), abs(xi[2])) < tol:
            break
    return se2.from_matrix(m)


def forward_refine(samples, cur: np.ndarray, motion: np.ndarray, affine: np.ndarray, *,
                   iterations: int, tol: float = 1e-5) -> np.ndarray:
    """Gauss-Newton on ``sum_p [cur(M x_p) - ref(x_p)]^2`` with the left update
    ``M <- exp(xi) . M``: the least-squares condition of ``geo.direct_refine`` (which polishes
    KISS-ICP's result, so both paths end at the same optimum), written for the inner loop:
    ``cur`` and its gradients as one 3-channel image once per frame, per iteration one bilinear
    lookup of it at the N samples and the Jacobian from them without (N, 2, 3) temporaries.
    ``samples``: ``geo.grid_samples(ref)``; ``cur``: (H, W) float32; ``motion``: (3,) start,
    mm/mm/rad; ``tol``: stop when every component of the step is below it (mm, rad)."""
    p_px, p_hand, _, ref_vals = samples
    h, w = cur.shape
    stack = cv2.merge([cur, cv2.Sobel(cur, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
                       cv2.Sobel(cur, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)])
    a = np.vstack([affine, [0.0, 0.0, 1.0]])
    a_inv, lin_inv = np.linalg.inv(a), np.linalg.inv(affine[:, :2])
    m = se2.to_matrix(np.asarray(motion, np.float64))
    for _ in range(iterations):
        warp = a_inv @ m @ a
        q = p_px @ warp[:2, :2].T + warp[:2, 2]
        inside = (q[:, 0] >= 1) & (q[:, 1] >= 1) & (q[:, 0] <= w - 2) & (q[:, 1] <= h - 2)
        if np.count_nonzero(inside) < 10:
            break
        qi = q[inside].astype(np.float32)
        vals = cv2.remap(stack, qi[None, :, 0], qi[None, :, 1], cv2.INTER_LINEAR)[0].astype(np.float64)
        x = p_hand[inside] @ m[:2, :2].T + m[:2, 2]
        jac = geo.value_jacobian(vals[:, 1:] @ lin_inv, x)  # d cur / d xi at the moved points
        xi = -_solve3(jac.T @ jac, jac.T @ (vals[:, 0] - ref_vals[inside]))
        m = _exp_matrix(xi) @ m
        if max(abs(xi[0]), abs(xi[1]), abs(xi[2])) < tol:
            break
    return se2.from_matrix(m)


def _solve3(hess: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(hess + 1e-9 tr(hess) I)^-1 b`` for a (3, 3) symmetric ``hess`` by the adjugate: the
    damped Gauss-Newton step, without LAPACK's per-call overhead (about 3x the arithmetic
    here); a singular system gives a zero step, as does one whose entries are so small
    (below ~1e-100, never a depth map's Hessian) that the cofactors underflow."""
    d = 1e-9 * (hess[0, 0] + hess[1, 1] + hess[2, 2])
    (a, b_, c), (_, e, f), (_, _, i) = hess.tolist()
    a, e, i = a + d, e + d, i + d
    ca, cb, cc = e * i - f * f, c * f - b_ * i, b_ * f - c * e
    ce, cf, ci = a * i - c * c, b_ * c - a * f, a * e - b_ * b_
    det = a * ca + b_ * cb + c * cc
    if not det or not math.isfinite(det):
        return np.zeros(3)
    x, y, z = b.tolist()
    return np.array([ca * x + cb * y + cc * z, cb * x + ce * y + cf * z,
                     cc * x + cf * y + ci * z]) / det


def _exp_matrix(xi: np.ndarray) -> np.ndarray:
    """(3, 3) homogeneous matrix of the SE(2) exponential of (3,) ``xi`` (gtsam order; the
    same map as ``fusion.se2.exp``, written out: it runs in the inner loop)."""
    t = float(xi[2])
    c, s = math.cos(t), math.sin(t)
    a, b = (s / t, (1.0 - c) / t) if abs(t) > 1e-9 else (1.0, 0.5 * t)
    x, y = a * xi[0] - b * xi[1], b * xi[0] + a * xi[1]
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def fourier_mellin_rotation(ref: np.ndarray, cur: np.ndarray, *, predicted: float = 0.0,
                            bins: int = BINS, ref_spectrum: np.ndarray | None = None
                            ) -> tuple[float, float]:
    """Rotation (rad, the sign of :func:`global_warp`'s) that turns (H, W) ``ref`` into ``cur``
    and the phase-correlation peak (0..1) of their polar magnitude spectra. Magnitude spectra
    do not change with translation, and a rotation of the image is a cyclic shift along the
    angle axis of its polar spectrum (the Fourier-Mellin idea without the scale axis: the gel
    does not change scale). The spectra are symmetric, so the angle is known modulo pi: the
    candidate nearest ``predicted`` is returned. ``ref_spectrum``: ``_polar_spectrum(ref, bins)``
    when the caller keeps it (a keyframe is the reference of many steps)."""
    spec = _polar_spectrum(ref, bins) if ref_spectrum is None else ref_spectrum
    (_, dy), resp = cv2.phaseCorrelate(spec, _polar_spectrum(cur, bins))
    angle = dy * 2.0 * np.pi / bins
    angle = predicted + (angle - predicted + np.pi / 2) % np.pi - np.pi / 2  # nearest mod pi
    return float(angle), float(resp)


def _polar_spectrum(img: np.ndarray, bins: int) -> np.ndarray:
    """(bins, R) polar map (rows: angle) of the log-magnitude spectrum of the central square
    of ``img`` under a circular Hann window (a rectangular window's spectrum would not rotate
    with the image), radii 8-60 % of Nyquist (the lowest carry the window, the highest noise)."""
    h, w = img.shape
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    sq = img[y0:y0 + s, x0:x0 + s].astype(np.float32)
    f = cv2.dft(((sq - sq.mean()) * _disc_window(s)).astype(np.float64), flags=cv2.DFT_COMPLEX_OUTPUT)
    # OpenCV's float64 DFT: numpy's fft2 to float32 rounding (the result is float32), 1.7x faster
    spec = np.log1p(np.fft.fftshift(cv2.magnitude(f[..., 0], f[..., 1]))).astype(np.float32)
    polar = cv2.warpPolar(spec, (s // 2, bins), (s / 2, s / 2), s / 2,
                          cv2.INTER_LINEAR | cv2.WARP_POLAR_LINEAR)
    return np.ascontiguousarray(polar[:, int(0.08 * s / 2):int(0.6 * s / 2)])


@functools.lru_cache(maxsize=8)
def _disc_window(s: int) -> np.ndarray:
    """(s, s) float32 circular Hann window (read-only; built once per size)."""
    yy, xx = np.mgrid[:s, :s]
    r = np.minimum(np.hypot(yy - (s - 1) / 2, xx - (s - 1) / 2) / (s / 2), 1.0)
    win = (0.5 + 0.5 * np.cos(np.pi * r)).astype(np.float32)
    win.setflags(write=False)
    return win


def global_warp(ref: np.ndarray, cur: np.ndarray, *, predicted: float,
                ref_spectrum: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(2, 3) float32 pixel warp ref -> cur (``x -> R(a) (x + d)`` about the image centre) and
    the translation phase-correlation peak (0..1). Rotation candidates: Fourier-Mellin's
    (:func:`fourier_mellin_rotation`) and ``predicted`` (rad): below about 3 degrees the polar
    spectra's peak merges with their non-rotating part (pixel grid, borders), and then the
    prediction is the better start. Translation by phase correlation of ``cur`` rotated back
    by each candidate; the higher peak wins. ``ref_spectrum``: see
    :func:`fourier_mellin_rotation`."""
    ref, cur = ref.astype(np.float32), cur.astype(np.float32)
    h, w = ref.shape
    center = ((w - 1) / 2.0, (h - 1) / 2.0)
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    best: tuple[np.ndarray, float] | None = None
    fm = fourier_mellin_rotation(ref, cur, predicted=predicted, ref_spectrum=ref_spectrum)[0]
    for ang in (fm, predicted):
        rot = cv2.getRotationMatrix2D(center, -np.rad2deg(ang), 1.0)  # cv2: degrees, y down
        back = cv2.warpAffine(cur, rot, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        (dx, dy), resp = cv2.phaseCorrelate(ref, back, win)
        if best is None or resp > best[1]:
            best = (np.vstack([rot, [0, 0, 1]]) @ np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]]), resp)
    assert best is not None  # the loop runs twice
    return best[0][:2].astype(np.float32), float(best[1])
