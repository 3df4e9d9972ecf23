"""Depth from a GelSight image: photometric stereo with a ball calibration, Poisson integration.

GelSight (Johnson & Adelson 2009) lights the gel from several colours so each pixel's colour
change against the no-contact background encodes the surface gradient. The map colour ->
gradient is calibrated from presses of a ball of known radius (the standard procedure): inside
the contact circle the gradient of a spherical cap is known exactly, outside it is zero. Here
that map is a least-squares polynomial in the colour difference (:class:`PhotometricModel`),
optionally brightness-normalised and with the differences blurred at a few scales as extra
features (the real lab GelSight's shipped map: :mod:`estimators.depth_calibration`, docs/depth.md).
The gradient field is integrated with Frankot-Chellappa (projection onto integrable fields by
FFT). Single-channel (grey) sensors cannot give two gradients per pixel, so
:func:`intensity_depth` uses the shading difference as a height proxy instead.

Units: pixels in, millimetres out (``mm_per_px``); depth is positive into the gel.
"""

from __future__ import annotations

from typing import cast

from dataclasses import dataclass, replace

import cv2
import numpy as np
import scipy.linalg

from common.memo import ContentMemo
from estimators.errors import EstimatorError


def frankot_chellappa(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Integrate (H, W) gradients ``dz/du``, ``dz/dv`` (per pixel) into heights (H, W), zero mean.

    Frankot & Chellappa 1988: the least-squares integrable surface in the Fourier domain. The
    field is mirrored (even extension) so the borders are not forced periodic.
    """
    h, w = gx.shape
    gx2 = np.block([[gx, -gx[:, ::-1]], [gx[::-1, :], -gx[::-1, ::-1]]])
    gy2 = np.block([[gy, gy[:, ::-1]], [-gy[::-1, :], -gy[::-1, ::-1]]])
    wx = 2 * np.pi * np.fft.fftfreq(2 * w)[None, :]
    wy = 2 * np.pi * np.fft.fftfreq(2 * h)[:, None]
    denom = wx**2 + wy**2
    denom[0, 0] = 1.0
    z = (-1j * wx * np.fft.fft2(gx2) - 1j * wy * np.fft.fft2(gy2)) / denom
    z[0, 0] = 0.0
    return np.real(np.fft.ifft2(z))[:h, :w]


def _features(diff: np.ndarray, uv: np.ndarray, degree: int = 2) -> np.ndarray:
    """(N, C) colour differences and (N, 2) positions in [-1, 1] -> (N, F) features:
    1, d, d_i d_j (i <= j), d_i d_j d_k (degree 3) and d x (u, v) (the lights' falloff
    varies across the gel)."""
    n, c = diff.shape
    d = diff / 64.0
    quad = [d[:, i] * d[:, j] for i in range(c) for j in range(i, c)]
    cubic = [d[:, i] * d[:, j] * d[:, k] for i in range(c) for j in range(i, c)
             for k in range(j, c)] if degree >= 3 else []
    pos = [d * uv[:, :1], d * uv[:, 1:]]
    return np.column_stack([np.ones(n), d] + quad + cubic + pos)


def _to_gradient(n: np.ndarray, max_tilt: float = 0.97) -> np.ndarray:
    """(N, 2) in-plane parts of unit surface normals -> (N, 2) gradients ``n / n_z``; the
    normal is bounded where the gradient is not (a ball's rim is steep), so it is what the
    colour encodes nearly linearly; its length is clipped below ``max_tilt``."""
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n * np.minimum(1.0, max_tilt / np.maximum(norm, 1e-12))
    return n / np.sqrt(1.0 - np.sum(n * n, axis=1, keepdims=True))


def _positions(shape, v, u) -> np.ndarray:
    h, w = shape
    return np.stack([2.0 * u / (w - 1) - 1.0, 2.0 * v / (h - 1) - 1.0], axis=-1).reshape(-1, 2)


@dataclass(frozen=True)
class PhotometricModel:
    """Colour difference (0-255 scale, per channel) -> surface gradient (dz/dx, dz/dy), unitless.

    ``coef``: (F, 2) float64 on the features of :func:`_features`; ``channels``: C of the image.
    ``normalise``: ``"difference"`` (``I - I0``) or ``"brightness"`` (``(I - I0)`` over the
    background's per-pixel channel mean, x 128: the lights' falloff across the gel divides out).
    ``scales_mm``: extra Gaussian blurs (sigma, mm of gel) whose colour differences join the
    features: a little neighbourhood, so a rim's saturated colour and the halo outside the contact
    are told apart (docs/depth.md). Empty: the per-pixel map of before.
    """

    coef: np.ndarray
    channels: int
    degree: int = 2
    target: str = "gradient"  # or "normal": the map predicts the normal's in-plane part
    normalise: str = "difference"
    scales_mm: tuple[float, ...] = ()

    def gradients(self, image: np.ndarray, background: np.ndarray, *, blur_px: float = 1.0,
                  mm_per_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) ``dz/dx``, ``dz/dy`` of one image; ``mm_per_px`` is needed with ``scales_mm``."""
        diff = _colour_stack(image, background, self, blur_px, mm_per_px)
        v, u = np.mgrid[0:diff.shape[0], 0:diff.shape[1]]
        g = _features(diff.reshape(-1, diff.shape[2]), _positions(diff.shape[:2], v, u),
                      self.degree) @ self.coef
        if self.target == "normal":
            g = _to_gradient(g)
        return g[:, 0].reshape(diff.shape[:2]), g[:, 1].reshape(diff.shape[:2])


def _colour_stack(image, background, model, blur_px: float, mm_per_px: float | None) -> np.ndarray:
    """(H, W, C x (1 + len(scales_mm))) float32 colour differences the model's features use."""
    diff = _difference(image, background, model.channels, blur_px)
    if model.normalise == "brightness":
        bright = np.asarray(background, np.float32).reshape(diff.shape[:2] + (-1,)).mean(axis=2)
        diff = diff * (128.0 / np.maximum(bright, 1.0))[..., None]
    elif model.normalise != "difference":
        raise EstimatorError(f"PhotometricModel.normalise: expected 'difference' or 'brightness', "
                             f"got {model.normalise!r}")
    if not model.scales_mm:
        return diff
    if mm_per_px is None or mm_per_px <= 0:
        raise EstimatorError("PhotometricModel with scales_mm needs mm_per_px > 0")
    blurred = [cv2.GaussianBlur(diff, (0, 0), s / mm_per_px).reshape(diff.shape) for s in model.scales_mm]
    return np.concatenate([diff] + blurred, axis=2)


def _difference(image, background, channels: int, blur_px: float) -> np.ndarray:
    image, background = np.asarray(image), np.asarray(background)
    if image.shape != background.shape:
        raise EstimatorError(f"image {image.shape} and background {background.shape} differ in shape")
    diff = image.astype(np.float32) - background.astype(np.float32)
    diff = diff.reshape(diff.shape[:2] + (-1,))
    if diff.shape[2] != channels:
        raise EstimatorError(f"image: expected {channels} channel(s), got {diff.shape[2]}")
    if blur_px > 0:
        diff = cv2.GaussianBlur(diff, (0, 0), blur_px).reshape(diff.shape)
    return diff


def sphere_cap(shape: tuple[int, int], center_uv, radius_px: float, *, ball_radius_mm: float,
               mm_per_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True press of a ball: (depth mm, dz/dx, dz/dy, inside mask) on an (H, W) grid.

    Inside the contact circle of ``radius_px`` the gel takes the ball's shape: the cap
    ``z = sqrt(R^2 - r^2) - sqrt(R^2 - a^2)``, zero outside.
    """
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - center_uv[0]) * mm_per_px, (v - center_uv[1]) * mm_per_px
    r2, a = x**2 + y**2, radius_px * mm_per_px
    if a >= ball_radius_mm:
        raise EstimatorError(f"contact radius {a:.3f} mm must be below the ball radius {ball_radius_mm} mm")
    inside = r2 < a**2
    root = np.sqrt(np.maximum(ball_radius_mm**2 - r2, 1e-12))
    depth = np.where(inside, root - np.sqrt(ball_radius_mm**2 - a**2), 0.0)
    gx = np.where(inside, -x / root, 0.0)  # d(depth)/dx; depth grows towards the centre
    gy = np.where(inside, -y / root, 0.0)
    return depth, gx, gy, inside


def fit_photometric(images, background, centers, radii_px, *, ball_radius_mm: float,
                    mm_per_px: float, blur_px: float = 1.0, edge: float = 1.0,
                    outer: float = 1.0, stride: int = 3, degree: int = 2,
                    target: str = "gradient", normalise: str = "difference",
                    scales_mm: tuple[float, ...] = ()) -> PhotometricModel:
    """Least-squares colour -> gradient map from ball presses (lists of (H, W[, C]) images,
    (u, v) centres and radii in px). Pixels within ``edge`` x radius teach the cap's gradient,
    pixels beyond ``outer`` x radius teach zero, a rim band in between (``edge < outer``) is
    left out. Default 1.0 / 1.0: the labelled circle is the contact's boundary (inside the cap,
    outside zero); leaving out 0.9-1.3 let the untaught rim ramp down by about 0.5 mm and
    biased the real presses by +0.2 mm (rms 0.30 -> 0.25 mm, docs/estimators.md).
    ``normalise`` / ``scales_mm``: see :class:`PhotometricModel` (the defaults keep the
    per-pixel difference map)."""
    proto = photometric_prototype(background, degree=degree, target=target, normalise=normalise,
                                  scales_mm=scales_mm)
    rows = [calibration_rows(img, background, proto, c, r, ball_radius_mm=ball_radius_mm,
                             mm_per_px=mm_per_px, blur_px=blur_px, edge=edge, outer=outer, stride=stride)
            for img, c, r in zip(images, centers, radii_px)]
    return solve_photometric(proto, rows)


def photometric_prototype(background, *, degree: int = 2, target: str = "gradient",
                          normalise: str = "difference", scales_mm=()) -> PhotometricModel:
    """A :class:`PhotometricModel` with the settings and no coefficients yet ((0, 2))."""
    background = np.asarray(background)
    return PhotometricModel(coef=np.zeros((0, 2)), channels=1 if background.ndim == 2 else background.shape[2],
                            degree=degree, target=target, normalise=normalise, scales_mm=tuple(scales_mm))


def solve_photometric(proto: PhotometricModel, rows) -> PhotometricModel:
    """Least-squares coefficients from a list of :func:`calibration_rows` (features, gradients)."""
    return solve_normal(proto, [normal_equations(r, target=proto.target) for r in rows])


def solve_normal(proto: PhotometricModel, eqs) -> PhotometricModel:
    """Least-squares coefficients from presses' :func:`normal_equations`, summed (each press
    reduced once, then reused by every fold of a cross-validation)."""
    if not eqs:
        raise EstimatorError("fit_photometric: no calibration presses given")
    a, b = cast(np.ndarray, sum(e[0] for e in eqs)), cast(np.ndarray, sum(e[1] for e in eqs))
    # columns scaled to unit norm (the features spread over 1e3): the same minimum as an SVD
    # lstsq on these well-determined fits, many times faster
    scale = np.sqrt(np.maximum(np.diag(a), 1e-24))
    a_s = a / np.outer(scale, scale) + 1e-10 * np.eye(len(a))
    coef = scipy.linalg.solve(a_s, b / scale[:, None], assume_a="pos") / scale[:, None]
    return replace(proto, coef=coef)


def normal_equations(rows: tuple[np.ndarray, np.ndarray], *, target: str = "gradient"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(F, F) ``X^T X`` and (F, 2) ``X^T y`` of one press's :func:`calibration_rows`."""
    f, g = rows
    if target == "normal":
        g = g / np.sqrt(1.0 + np.sum(g * g, axis=1, keepdims=True))
    return f.T @ f, f.T @ g


def calibration_rows(img, background, proto: PhotometricModel, c, r, *, ball_radius_mm: float,
                     mm_per_px: float, blur_px: float = 1.0, edge: float = 1.0, outer: float = 1.0,
                     stride: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """One press's (N, F) features and (N, 2) true cap gradients on a ``stride`` grid (the
    pixels :func:`fit_photometric` teaches)."""
    diff = _colour_stack(img, background, proto, blur_px, mm_per_px)
    _, gx, gy, _ = sphere_cap(diff.shape[:2], c, r, ball_radius_mm=ball_radius_mm, mm_per_px=mm_per_px)
    v, u = np.mgrid[0:diff.shape[0]:stride, 0:diff.shape[1]:stride]
    rr = np.hypot(u - c[0], v - c[1]) / r
    sel = (rr < edge) | (rr > outer)
    v, u = v[sel], u[sel]
    return (_features(diff[v, u], _positions(diff.shape[:2], v, u), proto.degree),
            np.stack([gx[v, u], gy[v, u]], axis=1))


def photometric_depth(image, background, model: PhotometricModel, *, mm_per_px: float,
                      blur_px: float = 1.0) -> np.ndarray:
    """(H, W) depth mm (into the gel, 0 at the no-contact level) from one GelSight image."""
    gx, gy = model.gradients(image, background, blur_px=blur_px, mm_per_px=mm_per_px)
    z = frankot_chellappa(gx, gy) * mm_per_px  # unitless slope x px spacing in mm
    # the integration constant: the gel is at rest where the colour did not change
    change = np.abs(_difference(image, background, model.channels, 2.0 * blur_px)).max(axis=2)
    rest = change < max(np.percentile(change, 50), 1e-6)
    return z - np.median(z[rest])


def intensity_depth(image, background, *, mm_per_level: float, blur_px: float = 1.0) -> np.ndarray:
    """Height proxy for one-channel sensors: ``mm_per_level x |I - I_background|`` (H, W) mm."""
    diff = _difference(image, background, 1 if np.asarray(image).ndim == 2 else np.asarray(image).shape[2],
                       blur_px)
    return mm_per_level * np.abs(diff).mean(axis=2)


# -- height proxy: the gel's blurred high-pass (tactile slip's imprint, tactile ICP's depth) --
def lowpass(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian low-pass of (H, W[, C]) float32; wide kernels run at a quarter size (~6x faster,
    the result is smooth anyway)."""
    if sigma < 4.0:
        return cv2.GaussianBlur(img, (0, 0), sigma)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
    return cv2.resize(cv2.GaussianBlur(small, (0, 0), sigma / 4.0), (w, h), interpolation=cv2.INTER_LINEAR)


def _highpass(gray: np.ndarray, sigma) -> tuple[np.ndarray, np.ndarray]:
    hp = gray - lowpass(gray, float(sigma))
    out = (hp, cv2.GaussianBlur(hp, (0, 0), 1.0))
    for a in out:
        a.flags.writeable = False  # shared between tactile slip and tactile ICP
    return out


#: tactile slip's imprint and tactile ICP's height proxy are the same blurred high-pass of the
#: same gel frame: computed once per frame, not twice
_HIGHPASS: ContentMemo[tuple[np.ndarray, np.ndarray]] = ContentMemo(_highpass, size=4)


def gel_highpass(gray: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """(high-pass, high-pass blurred by a 1 px Gaussian) of an (H, W) float32 gel image, both
    (H, W) float32 read-only: ``gray - lowpass(gray, sigma)`` and its blur, computed once per
    distinct frame (NaN-free input: the content comparison treats NaN as unequal)."""
    return _HIGHPASS.get(np.asarray(gray, np.float32), float(sigma))
