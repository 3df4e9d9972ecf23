"""Seeded synthetic sequences for the classical estimator tests: a textured object moved by
known rigid in-hand motions, rendered through the same ``hand_from_image`` convention the
simulator writes (hand (x, y) mm = A @ (u, v, 1); object points at step t are ``gt[t] . o``)."""

from __future__ import annotations

import cv2
import numpy as np

from fusion import se2

CAMERA = {"height": 80, "width": 120, "fx": 100.0, "fy": 100.0, "cx": 60.0, "cy": 40.0,
          "plane_distance_mm": 40.0,
          # image v grows along hand +x, u along hand -y: a rotation and a flip, to catch sign bugs
          "hand_from_image": [[0.0, 0.3, -12.0], [-0.3, 0.0, 18.0]],
          "finger_rects": [[0, 0, 12, 80], [108, 0, 120, 80]]}
TACTILE = {"height": 160, "width": 120, "channels": 1, "mm_per_px": 0.1,
           "hand_from_image": [[0.1, 0.0, -6.0], [0.0, -0.1, 8.0]], "markers": False}


def trajectory(n: int = 30, *, trans_mm: float = 3.0, rot_deg: float = 10.0,
               seed: int = 0) -> np.ndarray:
    """(n, 3) smooth pose changes from zero (mm, mm, rad)."""
    rng = np.random.default_rng(seed)
    s = np.sin(np.linspace(0, np.pi / 2, n))[:, None]
    end = np.array([rng.uniform(-1, 1) * trans_mm, rng.uniform(-1, 1) * trans_mm,
                    np.deg2rad(rot_deg) * rng.choice([-1, 1])])
    return s * end


def texture(size: int = 512, *, seed: int = 0, blur: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), blur)
    t = (t - t.mean()) / (t.std() + 1e-9)
    return t


def render(affine, shape, pose, tex, *, tex_mm_per_px: float, half_size_mm=None,
           background: float = 90.0, gain: float = 40.0, base: float = 160.0) -> np.ndarray:
    """(H, W) uint8 image of the textured object at hand-frame ``pose``."""
    h, w = shape
    a = np.asarray(affine, np.float64)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = a[0, 0] * u + a[0, 1] * v + a[0, 2]
    y = a[1, 0] * u + a[1, 1] * v + a[1, 2]
    inv = se2.inverse(np.asarray(pose, np.float64))
    c, s = np.cos(inv[2]), np.sin(inv[2])
    ox, oy = c * x - s * y + inv[0], s * x + c * y + inv[1]
    n = tex.shape[0]
    mx = (ox / tex_mm_per_px + n / 2).astype(np.float32)
    my = (oy / tex_mm_per_px + n / 2).astype(np.float32)
    val = base + gain * cv2.remap(tex.astype(np.float32), mx, my, cv2.INTER_LINEAR)
    if half_size_mm is not None:
        inside = (np.abs(ox) < half_size_mm[0]) & (np.abs(oy) < half_size_mm[1])
        val = np.where(inside, val, background)
    return np.clip(val + 0.5, 0, 255).astype(np.uint8)


def camera_frames(gt: np.ndarray, *, seed: int = 0, half_size_mm=(8.0, 6.0)) -> np.ndarray:
    tex = texture(seed=seed, blur=8.0)
    return np.stack([render(CAMERA["hand_from_image"], (80, 120), p, tex, tex_mm_per_px=0.08,
                            half_size_mm=half_size_mm) for p in gt])


def tactile_frames(gt: np.ndarray, *, seed: int = 0, gain: float = 40.0) -> np.ndarray:
    """The imprint of a textured surface larger than the gel: shaded height texture."""
    tex = texture(seed=seed + 1, blur=4.0)
    return np.stack([render(TACTILE["hand_from_image"], (160, 120), p, tex, tex_mm_per_px=0.05,
                            gain=gain, base=120.0) for p in gt])


def flat_frames(n: int, shape, *, value: int = 120, seed: int = 0, noise: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = value + noise * rng.standard_normal((n,) + tuple(shape))
    return np.clip(img, 0, 255).astype(np.uint8)


def marker_frames(gt: np.ndarray, *, spacing_mm: float = 1.2, radius_mm: float = 0.25,
                  seed: int = 0) -> np.ndarray:
    """A flat gel whose dark dot markers move with the object (the stick phase)."""
    rng = np.random.default_rng(seed)
    a = np.asarray(TACTILE["hand_from_image"], np.float64)
    h, w = 160, 120
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = a[0, 0] * u + a[0, 1] * v + a[0, 2]
    y = a[1, 0] * u + a[1, 1] * v + a[1, 2]
    out = []
    for p in gt:
        inv = se2.inverse(p)
        c, s = np.cos(inv[2]), np.sin(inv[2])
        ox, oy = c * x - s * y + inv[0], s * x + c * y + inv[1]
        dx = ox - spacing_mm * np.round(ox / spacing_mm)
        dy = oy - spacing_mm * np.round(oy / spacing_mm)
        dot = np.exp(-(dx**2 + dy**2) / (2 * (radius_mm / 1.5) ** 2))
        img = 170.0 - 110.0 * dot + 1.5 * rng.standard_normal((h, w))
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.stack(out)
