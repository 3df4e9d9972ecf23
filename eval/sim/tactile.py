"""Tactile renderers: the object's surface in the GelSight window becomes a shaded gel image.

``shader`` (default, numpy/OpenCV): per frame the object's height texture is warped into the
window at the in-hand pose, pressed into the gel (indentation under a fixed pressure profile,
zero outside the object's outline, so edges show), smoothed elastically (Gaussian blur), and
shaded photometrically from three lights 120 deg apart through the surface normals, as a GelSight
sensor does (Johnson & Adelson 2009). Optional printed markers shift with the gel under shear;
vignetting and sensor noise come last. A flat surface yields the same, featureless imprint in
every frame. ``lights="gelsight"`` replaces the three lights by a linear model fitted on a real
GelSight (``GELSIGHT_LIGHTS``); the default stays what the shipped datasets and models were
rendered with. The ``taxim`` backend (``eval.sim.taxim_backend``, optional extra) implements
the same ``TactileRenderer`` protocol.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

from eval.sim.catalog import SimError
from eval.sim.geometry import TactileGeometry, warp_matrix
from eval.sim.markers import draw_markers, marker_grid
from eval.sim.textures import TextureImage

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
#: ``lights="gelsight"``: a linear photometric model I_k = bg_k - g_k (gx cos a_k + gy sin a_k) per
#: colour (R, G, B), fitted (R^2 about 0.95) on the 8 real presses of a 2 mm ball in
#: ../shared/data/real/gelsight_ball_press by ``bench/sim_realism.py`` ("light_fit"); a_k in image
#: axes (u right, v down), g_k grey levels per unit slope, bg_k the real no-contact frame's mean.
GELSIGHT_LIGHTS = {"azimuth_deg": (-2.0, -117.0, 128.0), "gain_per_slope": (59.7, 40.5, 37.0),
                   "background_rgb": (129.7, 133.5, 140.2)}


class TactileRenderer(Protocol):
    """Renders one tactile frame (H, W) or (H, W, C) uint8 per call. A backend with ``batched``
    True also has ``render_batch(*, q (N, 3), shear_mm (N, 2)) -> (N, H, W[, C])``, which callers
    should prefer (``taxim`` renders whole batches per call)."""

    name: str
    batched: bool

    def render(self, *, q: np.ndarray, shear_mm: np.ndarray) -> np.ndarray:
        """``q`` (3,) in-hand object pose mm/mm/rad; ``shear_mm`` (2,) gel shear in hand x, y."""
        ...


class ShaderTactileRenderer:
    """Fast photometric GelSight model; see the module docstring."""

    name = "shader"
    batched = False

    def __init__(self, *, geometry: TactileGeometry, texture: TextureImage,
                 rng: np.random.Generator, indent_mm: float = 0.35, elastic_px: float = 1.2,
                 elevation_deg: float = 35.0, noise_std: float = 2.0, gain: float = 2.5,
                 saturation: float = 0.3, lights: str = "default"):
        if lights not in ("default", "gelsight"):
            raise SimError(f"shader lights {lights!r}: expected 'default' or 'gelsight'")
        self.g, self.tex, self.rng = geometry, texture, rng
        self.saturation = saturation  # 3 channels only; see _shade
        self.lights = lights  # 'default' made the shipped data; 'gelsight': fitted on a real sensor
        self.indent, self.elastic, self.noise_std = indent_mm, elastic_px, noise_std
        self.gain = gain  # gel and camera contrast: real GelSight shading is strong
        self._tex_from_obj = texture.image_from_object()
        self._hand_from_img = geometry.hand_from_image()
        h, w = geometry.height, geometry.width
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xs - (w - 1) / 2) / w) ** 2 + ((ys - (h - 1) / 2) / h) ** 2
        self._pressure = (1.0 - 1.2 * r2).astype(np.float32)  # finger pressure peaks at the centre
        self._vignette = (1.0 - 0.8 * r2).astype(np.float32)
        el = np.deg2rad(elevation_deg)
        az = np.deg2rad(90.0 + 120.0 * np.arange(3)) + rng.uniform(-0.05, 0.05)
        self._lights = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                        np.full(3, np.sin(el))]).astype(np.float32)
        self._base = np.array([150.0, 140.0, 160.0], np.float32) * rng.uniform(0.95, 1.05, 3).astype(np.float32)
        self._markers = marker_grid(geometry.height, geometry.width) if geometry.markers else None
        # One warped field per frame: the indentation inside the outline plus the surface height.
        self._field = np.ascontiguousarray(indent_mm * texture.image[..., 1] + texture.image[..., 0])
        self._inside = np.ascontiguousarray(texture.image[..., 1])
        # 1 channel: the luma of the three shaded channels is linear in n . L_k (no clamp per light).
        c = _LUMA * self._base
        lz = self._lights[:, 2]
        self._gray = (float(c.sum() * (1 - gain)), float(gain * c.sum()),
                      float(gain * (c * self._lights[:, 0] / lz).sum()),
                      float(gain * (c * self._lights[:, 1] / lz).sum()))

    def _gradients(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface slopes dz/dx, dz/dy (mm/mm) and 1 / |(-gx, -gy, 1)|, each (H, W)."""
        s = 8.0 * self.g.mm_per_px
        gx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / s)
        gy = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / s)
        return gx, gy, 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)

    def _shade(self, z: np.ndarray) -> np.ndarray:
        """(H, W, C) intensities before vignetting: base * (1 + gain (n . L_k / L_z,k - 1))."""
        gx, gy, inv = self._gradients(z)
        if self.lights == "gelsight":
            c = GELSIGHT_LIGHTS
            # A portrait window is the sensor's landscape image turned by 90 deg, as in taxim.
            turn = 90.0 if self.g.height > self.g.width else 0.0
            az = np.deg2rad(np.asarray(c["azimuth_deg"], np.float32) + turn)
            rgb = (np.asarray(c["background_rgb"], np.float32)
                   - np.asarray(c["gain_per_slope"], np.float32)
                   * (gx[..., None] * np.cos(az) + gy[..., None] * np.sin(az)))
            return rgb @ _LUMA[:, None] if self.g.channels == 1 else rgb
        if self.g.channels == 1:
            a, b, cx, cy = self._gray
            return (a + inv * (b - cx * gx - cy * gy))[..., None]
        lx, ly, lz = self._lights[:, 0:1, None], self._lights[:, 1:2, None], self._lights[:, 2:3, None]
        dots = (lz - gx[None] * lx - gy[None] * ly) * inv[None] / lz
        shade = np.moveaxis(np.maximum(1.0 + self.gain * (dots - 1.0), 0.0), 0, -1) * self._base
        # Real GelSight colour is faint (median HSV saturation about 30/255 on the frames in
        # ../shared/data/real against 184 for this shading on tape_a): keep the luma, scale chroma.
        luma = shade @ _LUMA[:, None]
        return luma + self.saturation * (shade - luma)

    def render(self, *, q: np.ndarray, shear_mm: np.ndarray) -> np.ndarray:
        size = (self.g.width, self.g.height)
        m = warp_matrix(self._tex_from_obj, q, self._hand_from_img)
        field = cv2.warpAffine(self._field, m, size, flags=_FLAGS, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)
        z = cv2.GaussianBlur(self._pressure * field, (0, 0), self.elastic)  # elastic smoothing
        img = self._shade(z) * self._vignette[..., None]
        if self._markers is not None:
            inside = cv2.warpAffine(self._inside, m, size, flags=_FLAGS,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            shift = np.asarray(shear_mm, np.float32)[:2] / self.g.mm_per_px
            img = draw_markers(np.ascontiguousarray(img), self._markers, inside, shift)
        if self.noise_std > 0:
            img = img + self.rng.standard_normal(img.shape, dtype=np.float32) * self.noise_std
        out = np.clip(img, 0, 255).astype(np.uint8)
        return out[..., 0] if self.g.channels == 1 else out
