"""Camera renderer: the object's face between the fingers over a green-cloth background.

Per sequence the object's texture (gray * alpha, alpha) and the cloth are precomputed; per frame
they are warped with ``cv2.warpAffine`` to the in-hand pose. The cloth is fixed in the world, so it
moves with the object but at a larger depth (parallax). Motion blur averages the frame with the
pose one 30 Hz sample earlier; lighting drifts slowly; the fingers hide fixed pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from eval.sim.geometry import CameraGeometry, warp_matrix
from eval.sim.textures import TextureImage

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
#: Green cloth (R, G, B) = (40, 110, 50) in ITU-R 601 luma; the camera image is gray.
CLOTH_GRAY = 0.299 * 40 + 0.587 * 110 + 0.114 * 50


class CameraRenderer:
    """Renders (H, W) uint8 frames of one object; all randomness comes from ``rng``."""

    def __init__(self, *, geometry: CameraGeometry, texture: TextureImage,
                 rng: np.random.Generator, noise_std: float = 2.5, blur: float = 0.35,
                 drift: float = 0.08):
        self.g, self.tex, self.noise_std, self.blur = geometry, texture, noise_std, blur
        self.rng = rng
        self._tex_from_obj = texture.image_from_object()
        # Separate 1-channel planes: cv2.warpAffine is several times slower on 2-channel float.
        self._planes = [np.ascontiguousarray(texture.image[..., k]) for k in range(2)]
        self._hand_from_img = geometry.hand_from_image()
        self._bg_hand_from_img = geometry.hand_from_image(geometry.background_distance_mm)
        self._cloth = self._make_cloth(rng)
        self._tex_from_cloth = self._cloth.image_from_object()
        h, w = geometry.height, geometry.width
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xs - geometry.cx) / w) ** 2 + ((ys - geometry.cy) / h) ** 2
        self._vignette = (1.0 - 0.6 * r2).astype(np.float32)
        self._ramp = ((xs - geometry.cx) / w).astype(np.float32)
        self._drift = (drift * rng.uniform(0.5, 1.0), rng.uniform(0.05, 0.2), rng.uniform(0, 6.3))
        self._fingers = self._make_fingers(rng)

    def _make_cloth(self, rng: np.random.Generator) -> TextureImage:
        """Cloth texture around the contact point, 1 mm/px: a faint weave and fold shading."""
        size = 400
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
        weave = 2.0 * np.sin(xx * 2.1) * np.sin(yy * 2.1)
        folds = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), 12)
        folds *= 4.0 / (folds.std() + 1e-9)
        return TextureImage((CLOTH_GRAY + weave + folds).astype(np.float32), 1.0, (-200.0, -200.0))

    def _make_fingers(self, rng: np.random.Generator) -> list[tuple[slice, slice, np.ndarray]]:
        out = []
        for u0, v0, u1, v1 in self.g.finger_rects():
            patch = 45 + 4 * rng.standard_normal((v1 - v0, u1 - u0))
            out.append((slice(v0, v1), slice(u0, u1), np.clip(patch, 0, 255).astype(np.uint8)))
        return out

    def _warp_object(self, q: np.ndarray) -> list[np.ndarray]:
        """[gray * alpha, alpha], each (H, W) float32, of the object at in-hand pose ``q``."""
        m = warp_matrix(self._tex_from_obj, q, self._hand_from_img)
        return [cv2.warpAffine(p, m, (self.g.width, self.g.height), flags=_FLAGS,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0) for p in self._planes]

    def render(self, *, q: np.ndarray, q_prev: np.ndarray, world: np.ndarray,
               world_prev: np.ndarray, t: float) -> np.ndarray:
        """Frame at in-hand object pose ``q`` (3,) and cloth pose ``world`` (3,) (the pose change
        since contact); ``*_prev`` are the poses 1/30 s earlier (motion blur); ``t`` seconds."""
        obj = self._warp_object(q)
        if self.blur > 0:  # the object moves fast in the view; the faint distant cloth needs no blur
            prev = self._warp_object(q_prev)
            obj = [cv2.addWeighted(a, 1 - self.blur, b, self.blur, 0.0) for a, b in zip(obj, prev)]
        m_bg = warp_matrix(self._tex_from_cloth, world, self._bg_hand_from_img)
        bg = cv2.warpAffine(self._cloth.image, m_bg, (self.g.width, self.g.height), flags=_FLAGS,
                            borderMode=cv2.BORDER_REFLECT)
        img = obj[0] + (1.0 - obj[1]) * bg
        amp, freq, phase = self._drift
        gain = 1.0 + amp * np.sin(2 * np.pi * freq * t + phase)
        img = img * (gain * self._vignette) + (20.0 * amp * np.cos(freq * t)) * self._ramp
        if self.noise_std > 0:
            img = img + self.rng.standard_normal(img.shape, dtype=np.float32) * self.noise_std
        out = np.clip(img, 0, 255).astype(np.uint8)
        for rows, cols, patch in self._fingers:
            out[rows, cols] = patch
        return out
