"""Named gel profiles for the shader tactile renderer: ``default`` (what the shipped datasets and
models were made with) and ``real`` (fitted on the real GelSight frames in
``../shared/data/real`` by ``bench/sim_realism.py --fit``; ``docs/sim_realism.md``).

The default renderer is untouched by this module: ``gel="default"`` never reaches it. A profile
other than the default renders through :class:`ProfiledShaderRenderer`, which keeps the shader's
photometric model and changes what the real frames showed it gets wrong: contrast per unit
slope (about 20x lower on a real gel, in grey), the gel's elastic smoothing (a real gel drapes
past the contact), a static fixed pattern plus spatially correlated pixel noise (compressed
video), the vignetting, and printed markers sized, spaced and shaded as measured.
Grey levels are on the 0-255 scale at the rendered resolution; lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from eval.sim.catalog import SimError
from eval.sim.geometry import TactileGeometry, warp_matrix
from eval.sim.tactile import ShaderTactileRenderer
from eval.sim.textures import TextureImage

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP


@dataclass(frozen=True)
class RendererProfile:
    """Appearance of the gel for :class:`ProfiledShaderRenderer` (see the module docstring).

    ``gain``: the shader's photometric gain (contrast per slope is proportional to it);
    ``elastic_mm``: std of the gel's elastic smoothing; ``indent_mm``: press depth at the edge of
    an object's outline; ``noise_std`` / ``noise_corr_px``: per-frame pixel noise and its Gaussian
    correlation length (0: white); ``pattern_std`` / ``pattern_corr_px``: the gel's static
    fixed pattern; ``vignette``: fractional fall-off of the background at the image corner;
    ``marker_spacing_mm``, ``marker_diameter_mm``, ``marker_contrast`` (grey levels darker than
    the gel, at the marker's centre) and ``marker_blur_px`` for gels with printed markers."""

    name: str
    gain: float
    elastic_mm: float
    indent_mm: float
    noise_std: float
    noise_corr_px: float
    pattern_std: float
    pattern_corr_px: float
    vignette: float
    marker_spacing_mm: float
    marker_diameter_mm: float
    marker_contrast: float
    marker_blur_px: float

    def replace(self, **changes) -> RendererProfile:
        """A copy with ``changes`` (field names of this class)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise SimError(f"RendererProfile: unknown field(s) {sorted(unknown)}")
        return RendererProfile(**{**self.__dict__, **changes})


#: The default shader's values expressed as a profile (for comparison; the default renderer
#: itself does not read this: byte-identical output is guaranteed by not touching its path).
DEFAULT = RendererProfile(name="default", gain=2.5, elastic_mm=0.18, indent_mm=0.35, noise_std=2.0,
                          noise_corr_px=0.0, pattern_std=0.0, pattern_corr_px=0.0, vignette=0.4,
                          marker_spacing_mm=2.25, marker_diameter_mm=0.75, marker_contrast=115.0,
                          marker_blur_px=0.0)

#: Fitted by ``python bench/sim_realism.py --fit`` on the real samples (medians over them); the
#: numbers behind each value are in docs/sim_realism.md.
REAL = RendererProfile(name="real", gain=0.2795, elastic_mm=0.9, indent_mm=0.35,
                       noise_std=0.6042, noise_corr_px=0.7, pattern_std=1.689,
                       pattern_corr_px=3, vignette=0.2427,
                       marker_spacing_mm=1.864, marker_diameter_mm=0.6345,
                       marker_contrast=66.16, marker_blur_px=0.7)

#: The real medians the ``real`` profile was fitted to (median of each sensor's median; the
#: ``--fit`` run of docs/sim_realism.md): statistic -> value, for the tolerance test.
REAL_TARGETS = {"contrast_per_slope": 8.484, "imprint_radius_ratio": 1.237, "noise_std": 0.558,
                "pattern_std": 1.627, "spectrum_slope": -2.94, "temporal_std": 0.6701,
                "temporal_spectrum_slope": -1.374, "corner_falloff": 0.2372,
                "marker_density_per_cm2": 29.58, "marker_diameter_mm": 0.6083,
                "marker_spacing_mm": 1.808, "marker_contrast": 58.37}

PROFILES = {"default": DEFAULT, "real": REAL}


def profile(name: str) -> RendererProfile:
    """The profile called ``name`` (``default`` or ``real``)."""
    if name not in PROFILES:
        raise SimError(f"gel profile {name!r}: expected one of {sorted(PROFILES)}")
    return PROFILES[name]


def _correlated(rng: np.random.Generator, shape, std: float, corr_px: float) -> np.ndarray:
    """(H, W) float32 Gaussian noise of ``std`` with a Gaussian correlation of ``corr_px``."""
    n = rng.standard_normal(shape, dtype=np.float32)
    if corr_px > 0:
        n = cv2.GaussianBlur(n, (0, 0), corr_px)
        n /= max(float(n.std()), 1e-6)
    return n * np.float32(std)


def marker_mask(geometry: TactileGeometry, spacing_mm: float, diameter_mm: float,
                contact: np.ndarray, shift_px: np.ndarray, blur_px: float) -> np.ndarray:
    """(H, W) float32 in [0, 1]: printed dots on a square grid of ``spacing_mm``, displaced by
    ``shift_px`` (2,) where ``contact`` (H, W) is 1 (the gel there moves with the object)."""
    h, w, s = geometry.height, geometry.width, geometry.mm_per_px
    step = spacing_mm / s
    ys, xs = np.mgrid[step / 2:h:step, step / 2:w:step]
    mask = np.zeros((h, w), np.float32)
    r = max(diameter_mm / s / 2, 0.5)
    frac = 4  # cv2.circle's sub-pixel bits: markers move smoothly under shear
    for x, y in zip(xs.ravel(), ys.ravel()):
        c = contact[min(int(y), h - 1), min(int(x), w - 1)]
        u, v = (x + c * shift_px[0]) * 2**frac, (y + c * shift_px[1]) * 2**frac
        cv2.circle(mask, (round(u), round(v)), round(r * 2**frac), 1.0, -1,
                   lineType=cv2.LINE_AA, shift=frac)
    return cv2.GaussianBlur(mask, (0, 0), blur_px) if blur_px > 0 else mask


class ProfiledShaderRenderer(ShaderTactileRenderer):
    """The shader with a :class:`RendererProfile`'s gel (see the module docstring)."""

    def __init__(self, *, geometry: TactileGeometry, texture: TextureImage, rng: np.random.Generator,
                 gel: RendererProfile | str, noise_std: float | None = None,
                 profile_noise: bool = False, **kwargs):
        p = profile(gel) if isinstance(gel, str) else gel
        self.profile = p
        self.name = f"shader/{p.name}"  # recorded as meta["generator"]["renderer"]
        super().__init__(geometry=geometry, texture=texture, rng=rng, gain=p.gain,
                         elastic_px=p.elastic_mm / geometry.mm_per_px,
                         indent_mm=kwargs.pop("indent_mm", p.indent_mm), noise_std=0.0, **kwargs)
        # the profile's noise unless the caller sets one (e.g. 0 for noise-free comparisons);
        # ``profile_noise``: the simulator config did not set one
        self.noise_std = p.noise_std if noise_std is None or profile_noise else float(noise_std)
        h, w = geometry.height, geometry.width
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = (((xs - (w - 1) / 2) / (w / 2)) ** 2 + ((ys - (h - 1) / 2) / (h / 2)) ** 2) / 2
        self._vignette = (1.0 - p.vignette * r2).astype(np.float32)  # r2 = 1 at the corners
        self._pattern = _correlated(rng, (h, w), p.pattern_std, p.pattern_corr_px)

    def render(self, *, q: np.ndarray, shear_mm: np.ndarray) -> np.ndarray:
        p, g = self.profile, self.g
        size = (g.width, g.height)
        m = warp_matrix(self._tex_from_obj, q, self._hand_from_img)
        field = cv2.warpAffine(self._field, m, size, flags=_FLAGS, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)
        z = cv2.GaussianBlur(self._pressure * field, (0, 0), self.elastic)
        img = self._shade(z) * self._vignette[..., None] + self._pattern[..., None]
        if g.markers:
            inside = cv2.warpAffine(self._inside, m, size, flags=_FLAGS,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            shift = np.asarray(shear_mm, np.float32)[:2] / g.mm_per_px
            dots = marker_mask(g, p.marker_spacing_mm, p.marker_diameter_mm, inside, shift,
                               p.marker_blur_px)
            img = img - np.float32(p.marker_contrast) * dots[..., None]
        if self.noise_std > 0:
            noise = np.stack([_correlated(self.rng, img.shape[:2], self.noise_std, p.noise_corr_px)
                              for _ in range(img.shape[2])], axis=-1)
            img = img + noise
        out = np.clip(img, 0, 255).astype(np.uint8)
        return out[..., 0] if g.channels == 1 else out
