"""Procedural object textures in the object's frame, rasterised once per object.

A texture image covers the object's bounding box plus a margin; pixel (u, v) is the object point
``(origin + u * res, origin + v * res)`` mm, so renderers reach it through one affine warp per
frame. All generators are deterministic in the ``seed`` they get.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from eval.sim.catalog import ObjectSpec, Outline, Tactile, Visual

_MARGIN_MM = 4.0


@dataclass(frozen=True)
class TextureImage:
    """An image over the object frame: ``image`` (H, W) or (H, W, C) float32, ``res`` mm/px,
    ``origin`` (2,) mm of pixel (0, 0)."""

    image: np.ndarray
    res: float
    origin: tuple[float, float]

    def image_from_object(self) -> np.ndarray:
        """3x3 affine taking object (x, y, 1) mm to texture pixel (u, v, 1)."""
        return np.array([[1 / self.res, 0, -self.origin[0] / self.res],
                         [0, 1 / self.res, -self.origin[1] / self.res], [0, 0, 1.0]])


def _grid(outline: Outline, res: float) -> tuple[int, int, tuple[float, float]]:
    w, h = outline.extent_mm()
    ox, oy = -w / 2 - _MARGIN_MM, -h / 2 - _MARGIN_MM
    return int(np.ceil((w + 2 * _MARGIN_MM) / res)), int(np.ceil((h + 2 * _MARGIN_MM) / res)), (ox, oy)


def outline_mask(outline: Outline, res: float) -> TextureImage:
    """Inside (1) / outside (0) mask of the outline, float32, anti-aliased by 4x supersampling."""
    nx, ny, origin = _grid(outline, res)
    ss = 4
    mask = np.zeros((ny * ss, nx * ss), np.uint8)
    to_px = lambda x, y: ((x - origin[0]) / res * ss, (y - origin[1]) / res * ss)  # noqa: E731
    if outline.kind == "polygon":
        pts = np.array([to_px(x, y) for x, y in outline.points_mm], np.int32)
        cv2.fillPoly(mask, [pts], 255)
    else:
        w, h = outline.size_mm
        c = to_px(0.0, 0.0)
        if outline.kind == "rect":
            p0, p1 = to_px(-w / 2, -h / 2), to_px(w / 2, h / 2)
            cv2.rectangle(mask, tuple(map(int, p0)), tuple(map(int, p1)), 255, -1)
        else:
            axes = (int(w / 2 / res * ss), int(h / 2 / res * ss))
            cv2.ellipse(mask, tuple(map(int, c)), axes, 0, 0, 360, 255, -1)
    small = cv2.resize(mask, (nx, ny), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    return TextureImage(small, res, origin)


def _bandlimited(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Zero-mean, unit-std Gaussian-filtered noise (features of about ``sigma_px`` pixels)."""
    n = rng.standard_normal(shape).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), max(sigma_px, 0.3))
    return (n - n.mean()) / (n.std() + 1e-9)


def _coords(shape: tuple[int, int], res: float, origin: tuple[float, float]):
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    return xs * res + origin[0], ys * res + origin[1]


def _prints(rng, img: np.ndarray, res: float, count: int, size_mm: tuple[float, float],
            amp: float, base: float) -> None:
    """Draw ``count`` random rectangles, ellipses and strokes (text-like) into ``img``."""
    h, w = img.shape
    for _ in range(count):
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        a = int(rng.uniform(*size_mm) / res)
        b = int(rng.uniform(*size_mm) / res)
        val = float(np.clip(base + amp * rng.choice([-1, 1]) * rng.uniform(0.5, 1.0), 0, 255))
        shape = rng.integers(3)
        if shape == 0:
            cv2.rectangle(img, (c[0] - a, c[1] - b // 2), (c[0] + a, c[1] + b // 2), val, -1)
        elif shape == 1:
            cv2.ellipse(img, c, (max(a, 1), max(b // 2, 1)), float(rng.uniform(0, 180)), 0, 360, val, -1)
        else:
            cv2.line(img, (c[0] - a, c[1]), (c[0] + a, c[1] + int(rng.integers(-b, b + 1))), val,
                     max(1, int(0.8 / res)))


def visual_texture(spec: ObjectSpec, *, res: float, seed: int) -> TextureImage:
    """Gray-level texture (0-255) with alpha: ``image`` (H, W, 2) = (gray * alpha, alpha)."""
    vis: Visual = spec.visual
    rng = np.random.default_rng(seed)
    mask = outline_mask(spec.outline, res)
    shape = mask.image.shape
    img = np.full(shape, vis.base, np.float32)
    img += 12.0 * vis.contrast * _bandlimited(rng, shape, 6.0 / res)  # shading of the surface
    amp = 110.0 * vis.contrast
    area = shape[0] * shape[1] * res * res / 100.0
    if vis.kind == "print":
        _prints(rng, img, res, int(vis.density * area), (1.0, 7.0), amp, vis.base)
    elif vis.kind == "label":
        band = np.zeros(shape, np.float32)
        _prints(rng, band, res, int(vis.density * area), (1.0, 6.0), amp, 0.0)
        _, ys = _coords(shape, res, mask.origin)
        inside = np.abs(ys) < vis.label_fraction * spec.outline.extent_mm()[1] / 2
        stripe = (amp * 0.5) * (np.abs(ys) > 0.9 * vis.label_fraction * spec.outline.extent_mm()[1] / 2)
        img = np.where(inside, img + band - stripe, img)
    elif vis.kind == "grain":
        xs, ys = _coords(shape, res, mask.origin)
        warp = 3.0 * _bandlimited(rng, shape, 8.0 / res)
        img += amp * 0.35 * np.sin(2 * np.pi * (ys + warp) / 2.5)
        img += amp * 0.2 * _bandlimited(rng, shape, 0.6 / res)
    img += 3.0 * rng.standard_normal(shape).astype(np.float32)  # fine grain
    img = np.clip(img, 0, 255)
    return TextureImage(np.dstack([img * mask.image, mask.image]).astype(np.float32), res, mask.origin)


def height_texture(spec: ObjectSpec, *, res: float, seed: int) -> TextureImage:
    """Surface height (mm) with the outline: ``image`` (H, W, 2) = (height * inside, inside)."""
    tac: Tactile = spec.tactile
    rng = np.random.default_rng(seed)
    mask = outline_mask(spec.outline, res)
    shape = mask.image.shape
    xs, ys = _coords(shape, res, mask.origin)
    a, k = tac.amplitude_mm, 2 * np.pi / tac.period_mm
    ang = np.deg2rad(tac.angle_deg)
    along = xs * np.cos(ang) + ys * np.sin(ang)
    if tac.kind == "ridges":
        h = a * np.sin(k * along)
    elif tac.kind == "rings":
        h = a * np.sin(k * np.hypot(xs, ys))
    elif tac.kind == "knurl":
        across = -xs * np.sin(ang) + ys * np.cos(ang)
        h = a * 0.5 * (np.abs(np.sin(k * along / 2)) + np.abs(np.sin(k * across / 2))) * 2 - a
    elif tac.kind == "bumps":
        h = a * _bandlimited(rng, shape, tac.period_mm / 4 / res)
    else:
        h = np.zeros(shape, np.float32)
    # Band-limited roughness with features of ~0.6 mm: what makes texture registrable.
    h = h + tac.roughness_mm * _bandlimited(rng, shape, 0.3 / res)
    h = h.astype(np.float32)
    return TextureImage(np.dstack([h * mask.image, mask.image]).astype(np.float32), res, mask.origin)
