"""The ``taxim`` tactile backend: the Taxim optical simulator (Si & Yuan, RA-L 2022) in JAX on CPU.

The PyPI package ``taxim`` (optional extra ``inhand[taxim]``) ships the calibration of a real
GelSight: a polynomial lookup from surface gradient to RGB, the gel pad's own dome and a recorded
no-contact frame. Per frame the object's height texture is warped into the window at the in-hand
pose and handed to Taxim, which presses it into the gel dome (pyramid of Gaussians for the
elastomer), shades it with the calibrated lookup and adds the real background. Frames are rendered
in batches of a fixed size (the last one padded) so JAX compiles once per window size.

Geometry: the calibration covers a 480x640 (landscape) image at 0.0295 mm/px, 14.2 x 18.9 mm. Our
window is portrait (160x120 at 0.15 mm/px, 24 x 18 mm), so height maps are turned by 90 degrees
into Taxim's landscape frame and back, and the whole calibrated window is stretched onto ours.
Taxim reads a map of our size as one of ``18.9 mm / 160 px`` = 0.118 mm/px, so heights are scaled
by that over our mm/px: the surface slopes, which are what a GelSight shows, stay true.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from eval.sim.catalog import SimError
from eval.sim.geometry import TactileGeometry, warp_matrix
from eval.sim.markers import draw_markers, marker_grid
from eval.sim.textures import TextureImage

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
_FAR_MM = 2.0  # outside the object's outline: this far from the gel, never in contact
CALIBRATIONS = ("gelsight", "gelsight_mini")


def require_taxim() -> None:
    """Raise a one-line ``SimError`` unless the extra is installed; imports nothing (callers check
    before writing output or forking workers)."""
    missing = [m for m in ("taxim", "jax") if importlib.util.find_spec(m) is None]
    if missing:
        raise SimError(f"tactile renderer 'taxim' needs the optional extra inhand[taxim] (missing "
                       f"{', '.join(missing)}): pip install 'inhand[taxim]', or use --tactile-renderer shader")


@lru_cache(maxsize=2)
def _simulator(calibration: str) -> Any:
    """One ``TaximJax`` per process and calibration on the JAX CPU device (building one compiles
    dozens of small kernels, about 10 s), so its jitted renderer is shared by every sequence."""
    if calibration not in CALIBRATIONS:
        raise SimError(f"taxim calibration {calibration!r}: expected one of {CALIBRATIONS}")
    require_taxim()
    try:
        import jax
        import taxim
        from taxim.taxim_jax import TaximJax
    except ImportError as exc:  # installed but broken (e.g. a jaxlib that does not match jax)
        raise SimError(f"tactile renderer 'taxim': cannot import the extra ({exc})") from None
    folder = taxim.CALIB_GELSIGHT if calibration == "gelsight" else taxim.CALIB_GELSIGHT_MINI
    return TaximJax(calib_folder=folder, device=jax.devices("cpu")[0])


class TaximTactileRenderer:
    """Taxim GelSight images of one object; see the module docstring. ``batched``: callers may
    hand over all poses of a sequence at once (``render_batch``)."""

    name = "taxim"
    batched = True

    def __init__(self, *, geometry: TactileGeometry, texture: TextureImage,
                 rng: np.random.Generator, noise_std: float = 2.0, press_depth_mm: float = 1.0,
                 shadow: bool = False, batch_size: int = 16, calibration: str = "gelsight"):
        if press_depth_mm <= 0 or batch_size < 1:
            raise SimError(f"taxim renderer: press_depth_mm {press_depth_mm} must be > 0 and "
                           f"batch_size {batch_size} >= 1")
        self.g, self.tex, self.rng = geometry, texture, rng
        self.noise_std, self.press, self.shadow, self.batch = noise_std, press_depth_mm, shadow, batch_size
        self.sim = _simulator(calibration)
        self._tex_from_obj = texture.image_from_object()
        self._hand_from_img = geometry.hand_from_image()
        # mm/px Taxim assumes for a map of our size (its window stretched onto ours).
        taxim_mm_per_px = self.sim.sensor_params.pixmm * self.sim.width / max(geometry.height, geometry.width)
        self._slope_scale = taxim_mm_per_px / geometry.mm_per_px
        self._height = np.ascontiguousarray(texture.image[..., 0])
        self._inside = np.ascontiguousarray(texture.image[..., 1])
        self._markers = marker_grid(geometry.height, geometry.width) if geometry.markers else None
        self._portrait = geometry.height > geometry.width  # Taxim's calibration is landscape

    def height_map(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Taxim height map (H, W) float32 mm (smaller = closer to the gel's camera; the object's
        relief protrudes towards it) and the contact mask (H, W) in [0, 1] at in-hand pose ``q``."""
        size = (self.g.width, self.g.height)
        m = warp_matrix(self._tex_from_obj, q, self._hand_from_img)
        h = cv2.warpAffine(self._height, m, size, flags=_FLAGS, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        inside = cv2.warpAffine(self._inside, m, size, flags=_FLAGS, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
        return (-self._slope_scale * h + _FAR_MM * (1.0 - inside)).astype(np.float32), inside

    def _taxim(self, maps: np.ndarray) -> np.ndarray:
        """(N, H, W) height maps -> (N, H, W, 3) float32 RGB in [0, 1], in fixed-size batches."""
        if self._portrait:
            maps = np.rot90(maps, 1, axes=(1, 2))
        n, out = len(maps), []
        for i in range(0, n, self.batch):
            chunk = maps[i:i + self.batch]
            pad = self.batch - len(chunk)
            if pad:  # the same shape every call: no recompilation
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
            img = self.sim.render(np.ascontiguousarray(chunk, np.float32), with_shadow=self.shadow,
                                  press_depth=self.press)
            out.append(np.asarray(img, np.float32)[:len(chunk) - pad])
        rgb = np.concatenate(out)
        return np.rot90(rgb, -1, axes=(1, 2)) if self._portrait else rgb

    def render_batch(self, *, q: np.ndarray, shear_mm: np.ndarray) -> np.ndarray:
        """``q`` (N, 3) in-hand poses mm/mm/rad, ``shear_mm`` (N, 2) -> (N, H, W[, C]) uint8."""
        q, shear = np.atleast_2d(q), np.atleast_2d(shear_mm)
        maps, contacts = zip(*(self.height_map(p) for p in q))
        imgs = 255.0 * self._taxim(np.stack(maps))
        if self.g.channels == 1:
            imgs = imgs @ _LUMA[:, None]
        out = []
        for img, contact, s in zip(imgs, contacts, shear):
            img = np.ascontiguousarray(img, np.float32)
            if self._markers is not None:
                img = draw_markers(img, self._markers, contact, np.asarray(s, np.float32) / self.g.mm_per_px)
            if self.noise_std > 0:
                img = img + self.rng.standard_normal(img.shape, dtype=np.float32) * self.noise_std
            out.append(np.clip(img, 0, 255).astype(np.uint8))
        frames = np.stack(out)
        return frames[..., 0] if self.g.channels == 1 else frames

    def render(self, *, q: np.ndarray, shear_mm: np.ndarray) -> np.ndarray:
        """One frame (H, W[, C]) uint8; prefer ``render_batch`` (a call costs a whole batch)."""
        return self.render_batch(q=np.asarray(q)[None], shear_mm=np.asarray(shear_mm)[None])[0]
