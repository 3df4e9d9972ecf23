"""Input-quality detectors that work from the frames alone (no oracle, no labels).

Each statistic is scale-free (a correlation, a spectral ratio, a share of blocks, a ratio to the
reference frame), so the same thresholds hold at 80x120 and at 480x640 and for camera and gel
alike. A detector never silences an estimator: it names what it saw (the flag constants below go
into :attr:`fusion.types.Measurement.health`) and the estimator inflates its covariance or, where
the input carries no information at all, returns its "lost" covariance.

- **noise**: a frame replaced by (or drowned in) sensor noise loses its spatial correlation:
  the lag-1 autocorrelation of natural and gel images is 0.77-0.99 (measured on the real
  recordings at 80x120 to 240x320) and the spectral flatness (geometric / arithmetic mean of
  the power spectrum) 0.005-0.06; white noise gives 0.0 and 0.56. Flag below ``noise_correlation``
  and above ``noise_flatness``.
- **blackout**: contrast (standard deviation) collapses against the reference frame, or an
  image is constant (dead sensor, dropped frame painted one value).
- **frozen**: a frame identical to its predecessor, bit for bit: real sensors and the simulator
  both carry pixel noise, so two equal frames mean a stuck driver, not a still scene.
- **occluded**: a sudden change of a large part, but not all, of an 8x8 grid of blocks against
  the last clean frame (an object passing in front, a painted box); the block grid, not pixels,
  sets the scale.
- **contact lost** (tactile): the imprint's strength (contrast of the gel's high-pass) fades
  against the contact reference; the fade is evidence (of slip or release), reported as
  ``contact_fade`` in [0, 1]. :class:`ContactMonitor` does it for a consumer without a high-pass
  of its own (DGML): the contrast finer than a block of the occlusion grid
  (:func:`imprint_contrast`) against the first frame's (the grasp starts in contact).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from common.memo import ContentMemo

NOISE, BLACKOUT, FROZEN, OCCLUDED = "noise", "blackout", "frozen", "occluded"
CAMERA_NOISE, TACTILE_NOISE = "camera_noise", "tactile_noise"
CAMERA_BLACKOUT, TACTILE_BLACKOUT = "camera_blackout", "tactile_blackout"
CAMERA_FROZEN, TACTILE_FROZEN = "camera_frozen", "tactile_frozen"
CAMERA_OCCLUDED, TACTILE_OCCLUDED = "camera_occluded", "tactile_occluded"
CONTACT_LOST = "contact_lost"
FLAT_SURFACE = "flat_surface"
TOO_FEW_FEATURES = "too_few_features"
LOST = "lost"  # the alignment itself failed (no quality cause found)

#: flags after which a frame carries no usable information (measurement withheld: lost covariance)
BLIND = frozenset({CAMERA_NOISE, TACTILE_NOISE, CAMERA_BLACKOUT, TACTILE_BLACKOUT})


def flag(modality: str, kind: str) -> str:
    """``"camera_noise"`` etc.: the modality-qualified name of a frame-quality flag."""
    return f"{modality}_{kind}"


def gray(img: np.ndarray) -> np.ndarray:
    """(H, W) float64 of an (H, W[, C]) image; NaN and inf become 0."""
    a = np.asarray(img)
    g = a.astype(np.float64) if a.dtype.kind in "biu" else np.nan_to_num(  # integers: all finite
        np.asarray(a, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return g.mean(axis=2) if g.ndim == 3 else g


def lag1_correlation(g: np.ndarray, *, centred: np.ndarray | None = None) -> float:
    """Mean of the horizontal and vertical lag-1 autocorrelation of an (H, W) image; 0 for a
    constant image (no structure to correlate). ``centred``: ``g - g.mean()`` if known."""
    a = g - g.mean() if centred is None else centred
    var = float(np.mean(a * a))
    if var < 1e-9 or min(a.shape) < 2:
        return 0.0
    return 0.5 * float(np.mean(a[:, 1:] * a[:, :-1]) + np.mean(a[1:] * a[:-1])) / var


def spectral_flatness(g: np.ndarray, *, centred: np.ndarray | None = None) -> float:
    """Geometric / arithmetic mean of the power spectrum (DC left out), in (0, 1]: about 0.56
    for white noise (the periodogram is exponentially distributed), near 0 for images.
    ``centred``: ``g - g.mean()`` if known."""
    p = np.abs(np.fft.rfft2(g - g.mean() if centred is None else centred))
    p = np.square(p, out=p).ravel()[1:]  # in place: the same values as ``** 2``
    mean = float(p.mean()) if p.size else 0.0
    if mean <= 1e-12:
        return 0.0
    return float(np.exp(np.mean(np.log(p + 1e-12 * mean))) / mean)


@functools.lru_cache(maxsize=32)
def _grid(h: int, w: int, blocks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row starts, column starts and (blocks, blocks) pixel counts of a regular grid of an
    (h, w) image (a block at least 1 px); built once per size (read-only)."""
    vs = np.linspace(0, h, blocks + 1).astype(int)[:-1]
    us = np.linspace(0, w, blocks + 1).astype(int)[:-1]
    rows = np.diff(np.append(vs, h)).clip(min=1)
    cols = np.diff(np.append(us, w)).clip(min=1)
    count = (rows[:, None] * cols[None, :]).astype(np.float64)
    for a in (vs, us, count):
        a.setflags(write=False)
    return vs, us, count


def block_means(g: np.ndarray, blocks: int) -> np.ndarray:
    """(blocks, blocks) means of an (H, W) image on a regular grid (a block at least 1 px).

    Two ``np.add.reduceat`` passes instead of a loop over blocks (the loop cost ~1 ms per frame,
    64 small reductions): ``reduceat`` gives a one-row block where two starts coincide, as the
    loop did. On integer-valued images (any uint8 frame) every partial sum is exact, so the
    means equal the loop's bit for bit."""
    vs, us, count = _grid(*g.shape, blocks)
    return np.add.reduceat(np.add.reduceat(g, vs, axis=0), us, axis=1) / count


def block_stats(g: np.ndarray, blocks: int) -> tuple[np.ndarray, np.ndarray]:
    """(blocks, blocks) means and standard deviations of an (H, W) image on a regular grid."""
    vs, us, count = _grid(*g.shape, blocks)
    mean = block_means(g, blocks)
    sq = np.add.reduceat(np.add.reduceat(g * g, vs, axis=0), us, axis=1) / count
    return mean, np.sqrt(np.maximum(sq - mean * mean, 0.0))


@dataclass(frozen=True)
class FrameStats:
    """The reference-free statistics of one frame (a pure function of its pixels and the grid):
    grey-level std, lag-1 correlation, (blocks, blocks) block means and, on first use, the
    spectral flatness. ``centred``: the grey frame minus its mean (read-only), kept for that."""

    std: float
    correlation: float
    means: np.ndarray
    centred: np.ndarray = field(repr=False)

    @functools.cached_property
    def flatness(self) -> float:
        """Spectral flatness, computed when first asked: the noise test needs it only when the
        correlation is low, and its FFT was about half of a frame's statistics (docs/speed.md)."""
        return spectral_flatness(self.centred, centred=self.centred)


def _frame_stats(g: np.ndarray, blocks: int) -> FrameStats:
    means = block_means(g, blocks)
    means.flags.writeable = False  # shared between detectors
    a = g - g.mean()  # what np.std, the correlation and the spectrum each computed first
    a.flags.writeable = False
    return FrameStats(std=float(np.sqrt(np.mean(a * a))), correlation=lag1_correlation(g, centred=a),
                      means=means, centred=a)


#: several estimators check the same frame in one step (tactile slip and ICP read the same gel)
_MEMO: ContentMemo[FrameStats] = ContentMemo(lambda raw, blocks: _frame_stats(gray(raw), blocks), size=8)


def frame_stats(img: np.ndarray, blocks: int) -> FrameStats:
    """:class:`FrameStats` of an (H, W[, C]) frame, computed once per distinct frame."""
    return _MEMO.get(np.asarray(img), int(blocks))


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of :class:`FrameQuality` (all ratios or normalised statistics)."""

    noise_correlation: float = 0.3  # lag-1 correlation below this ... (images 0.77-0.99)
    noise_flatness: float = 0.25  # ... and spectral flatness above it (white noise 0.56)
    blackout_contrast: float = 0.1  # std below this share of the reference frame's std
    blank_std: float = 1.0  # grey levels: a constant frame (uint8 quantisation) is blank anyway
    blocks: int = 8  # occlusion grid (blocks per side)
    occlusion_change: float = 0.25  # block mean change, share of the reference's p2-p98 range
    occlusion_share: float = 0.06  # at least this share of blocks changed ...
    occlusion_global: float = 0.9  # ... and at most this (all of it: blackout or light, not an occluder)
    occlusion_max_steps: int = 60  # an "occluder" that stays longer is the new scene
    contact_lost_fade: float = 0.6  # imprint strength below 1 - this of the contact reference


@dataclass(frozen=True)
class QualityReport:
    """What :meth:`FrameQuality.check` found: named flags and the statistics behind them."""

    flags: tuple[str, ...] = ()
    signals: dict = field(default_factory=dict)

    @property
    def blind(self) -> bool:
        """Whether the frame carries no information at all (noise or blackout)."""
        return bool(BLIND.intersection(self.flags))


class FrameQuality:
    """Per-stream detector with a little state: the reference (first) frame, the previous
    frame, the last clean frame's block statistics. ``modality``: ``"camera"`` or ``"tactile"``."""

    def __init__(self, *, modality: str, config: QualityConfig | None = None):
        self.modality = modality
        self.config = config or QualityConfig()

    def reset(self, *, first: np.ndarray) -> QualityReport:
        g = gray(first)
        self._ref_std = float(g.std())
        lo, hi = np.percentile(g, [2, 98])
        self._range = max(float(hi - lo), 8.0)
        self._prev = np.asarray(first).copy()
        self._clean = frame_stats(first, self.config.blocks).means
        self._occluded_for = 0
        return self.check(first, update=False)

    def check(self, img: np.ndarray, *, update: bool = True) -> QualityReport:
        """Flags and signals of one frame (and, with ``update``, remember it)."""
        cfg, raw = self.config, np.asarray(img)
        st = frame_stats(raw, cfg.blocks)
        std, corr = st.std, st.correlation
        signals = {"correlation": corr, "contrast_ratio": std / max(self._ref_std, 1e-6)}
        flags = list(self._blind(std, lambda: corr, lambda: st.flatness))
        if corr < cfg.noise_correlation:  # the noise test's second statistic, when it decides
            signals["flatness"] = st.flatness
        if not flags and update and raw.shape == self._prev.shape and np.array_equal(raw, self._prev):
            flags.append(flag(self.modality, FROZEN))
        if not flags:
            share = self._occlusion(st.means, update=update)
            signals["changed_share"] = share
            if self._occluded_for:
                flags.append(flag(self.modality, OCCLUDED))
        if update:
            self._prev = raw.copy()
        return QualityReport(flags=tuple(flags), signals=signals)

    def blind_flags(self, img: np.ndarray) -> tuple[str, ...]:
        """The flags of :meth:`check` that make a frame blind (blackout, noise), or ``()``; for
        a consumer that needs only those (DGML): the same decision without the occlusion grid,
        the frozen test or, unless the correlation is low, the spectrum. Remembers nothing."""
        g = gray(img)
        a = g - g.mean()
        return self._blind(float(np.sqrt(np.mean(a * a))), lambda: lag1_correlation(g, centred=a),
                           lambda: spectral_flatness(g, centred=a))

    def _blind(self, std: float, correlation: Callable[[], float],
               flatness: Callable[[], float]) -> tuple[str, ...]:
        """The blinding flag of a frame of grey-level ``std`` (blackout: no contrast, or far less
        than the reference's; noise: no lag-1 correlation and a flat spectrum), or ``()``; the
        correlation and flatness are asked for only when needed."""
        cfg = self.config
        if std < cfg.blank_std or (self._ref_std >= cfg.blank_std
                                   and std < cfg.blackout_contrast * self._ref_std):
            return (flag(self.modality, BLACKOUT),)
        if correlation() < cfg.noise_correlation and flatness() > cfg.noise_flatness:
            return (flag(self.modality, NOISE),)
        return ()

    def _occlusion(self, mean: np.ndarray, *, update: bool) -> float:
        """Share of blocks changed against the last clean frame (``mean``: the frame's block
        means); tracks the occluded state."""
        cfg = self.config
        changed = np.abs(mean - self._clean) > cfg.occlusion_change * self._range
        share = float(changed.mean())
        occluded = cfg.occlusion_share <= share <= cfg.occlusion_global
        if not update:
            return share
        if occluded and self._occluded_for < cfg.occlusion_max_steps:
            self._occluded_for += 1
        else:
            self._occluded_for = 0
            self._clean = mean  # clean (or a lasting change): the new baseline
        return share


def median(a: np.ndarray) -> float:
    """``float(np.median(a))`` of a finite array, by one partition (np.median's own steps
    without its copies and NaN checks; the same value)."""
    flat = np.asarray(a).ravel()
    k = flat.size // 2
    if flat.size % 2:
        return float(np.partition(flat, k)[k])
    return float(np.mean(np.partition(flat, [k - 1, k])[k - 1:k + 1]))


def imprint_strength(imprint: np.ndarray, noise: float) -> float:
    """Contrast of a gel's imprint above its pixel noise: ``sqrt(max(var - noise^2, 0))`` of an
    (H, W) high-pass image (grey levels)."""
    var = float(np.var(imprint))
    return float(np.sqrt(max(var - float(noise) ** 2, 0.0)))


def contact_fade(strength: float, reference: float) -> float:
    """How far an imprint has faded against the contact reference: ``1 - strength / reference``
    clipped to [0, 1] (0: as in contact, 1: gone)."""
    if reference <= 1e-9:
        return 0.0
    return float(np.clip(1.0 - strength / reference, 0.0, 1.0))


def imprint_contrast(g: np.ndarray, blocks: int = 8) -> float:
    """RMS of the within-block standard deviations of an (H, W) grey image on a ``blocks`` x
    ``blocks`` grid (grey levels): the contrast of detail finer than a block (a contact's
    imprint), without the smooth illumination and vignetting a gel keeps without contact (they
    vary little inside a block). Scale-free: a block is the same share of the image at any size."""
    _, sd = block_stats(np.asarray(g, np.float64), blocks)
    return float(np.sqrt(np.mean(sd * sd)))


class ContactMonitor:
    """Contact-loss detector of one tactile stream, from the frames alone: the first frame's
    :func:`imprint_contrast` is the contact reference, each later frame's fade against it is
    :func:`contact_fade`, and a fade above ``contact_lost_fade`` is :data:`CONTACT_LOST`. A
    reference below ``blank_std`` (a grasp that starts without an imprint) never flags: there
    is nothing to lose. Measured at DGML's 40x30 input on the paper preset: in-contact frames
    keep at least 0.49 of the first frame's contrast (all 414 grasps, none flagged), frames of
    the ``contact_lost`` corruption at most 0.33 (median 0.10); the 9 real
    ``gelsight_camera_slip`` grasps and the 6 GelSight Mini videos 0.93-1.40 (no flag). A real
    gel's markers and texture stay without contact: the ``gelsight_ball_press`` no-contact frame
    keeps 0.81-0.95 of a 2 mm ball press's contrast, so there a lost contact is not flagged
    (the detector errs towards the estimator's unflagged behaviour)."""

    def __init__(self, *, config: QualityConfig | None = None):
        self.config = config or QualityConfig()
        self._reference = 0.0

    def reset(self, *, first: np.ndarray) -> float:
        """Take ``first`` (H, W[, C]) as the contact reference; returns its contrast."""
        self._reference = imprint_contrast(gray(first), self.config.blocks)
        return self._reference

    def fade(self, img: np.ndarray) -> float:
        """``contact_fade`` in [0, 1] of an (H, W[, C]) frame against the reference."""
        if self._reference < self.config.blank_std:
            return 0.0
        return contact_fade(imprint_contrast(gray(img), self.config.blocks), self._reference)

    def lost(self, img: np.ndarray) -> bool:
        """Whether the frame's imprint has faded past ``contact_lost_fade``."""
        return self.fade(img) > self.config.contact_lost_fade
