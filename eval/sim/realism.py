"""Image statistics that say how real a GelSight frame looks, measured the same way on real and
simulated frames (``bench/sim_realism.py``, ``eval.sim.gel``).

Every statistic works on grey frames (the mean of the colour channels, as the estimators use)
resampled with area filtering to one common scale, ``SCALE_MM`` mm per pixel (the simulator's
default gel: 0.15 mm/px at 160x120), so grey levels, pixel spectra and marker sizes compare
across sensors of different resolution. Units: grey levels on the 0-255 scale, mm, slopes mm/mm.
"""

from __future__ import annotations

from itertools import pairwise

import cv2
import numpy as np

SCALE_MM = 0.15
BALL_R_MM = 2.0


def grey_at_scale(img: np.ndarray, mm_per_px: float, scale_mm: float = SCALE_MM) -> np.ndarray:
    """(H, W) or (H, W, C) frame at ``mm_per_px`` -> (H', W') float32 grey at ``scale_mm`` mm/px."""
    g = np.asarray(img, np.float32)
    g = g.mean(axis=2) if g.ndim == 3 else g
    f = mm_per_px / scale_mm
    if abs(f - 1.0) < 1e-6:
        return np.ascontiguousarray(g)
    size = (max(round(g.shape[1] * f), 1), max(round(g.shape[0] * f), 1))
    return cv2.resize(g, size, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)


def robust_std(x: np.ndarray) -> float:
    """Median absolute deviation scaled to a Gaussian's std (texture edges do not inflate it)."""
    x = np.asarray(x, np.float64).ravel()
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def spectrum_slope(residual: np.ndarray, band: tuple[float, float] = (0.06, 0.45)) -> float:
    """Log-log slope of the radially averaged power spectrum of ``residual`` (H, W) over ``band``
    cycles/px: 0 for white noise, negative for spatially correlated noise (JPEG, demosaicing)."""
    r = np.asarray(residual, np.float64)
    r = (r - r.mean()) * np.outer(np.hanning(r.shape[0]), np.hanning(r.shape[1]))
    p = np.abs(np.fft.fft2(r)) ** 2
    fy, fx = np.meshgrid(np.fft.fftfreq(r.shape[0]), np.fft.fftfreq(r.shape[1]), indexing="ij")
    f = np.hypot(fx, fy)
    edges = np.linspace(band[0], band[1], 13)
    k = np.digitize(f.ravel(), edges)
    centres, power = [], []
    for i in range(1, len(edges)):
        sel = k == i
        if sel.any():
            centres.append(0.5 * (edges[i - 1] + edges[i]))
            power.append(p.ravel()[sel].mean())
    return float(np.polyfit(np.log(centres), np.log(np.maximum(power, 1e-12)), 1)[0])


def spatial_noise(grey: np.ndarray, *, smooth_px: float = 1.5, detrend_px: float = 8.0) -> dict:
    """A no-contact frame minus a smoothed copy: the pixel noise plus the gel's fixed pattern.
    ``noise_std`` from ``grey - blur(smooth_px)``; ``pattern_std`` and the spectrum slope from
    ``grey - blur(detrend_px)`` (noise plus the gel's structure finer than the illumination)."""
    g = np.asarray(grey, np.float32)
    fine = g - cv2.GaussianBlur(g, (0, 0), smooth_px)
    detrended = g - cv2.GaussianBlur(g, (0, 0), detrend_px)
    return {"noise_std": robust_std(fine), "pattern_std": robust_std(detrended),
            "spectrum_slope": spectrum_slope(detrended)}


def temporal_noise(greys: list[np.ndarray]) -> dict:
    """Consecutive no-contact frames (each (H, W)): std of a frame-to-frame difference / sqrt 2
    (the noise that changes every frame) and the difference's spectrum slope."""
    diffs = [np.asarray(b, np.float32) - np.asarray(a, np.float32) for a, b in pairwise(greys)]
    # plain std: a video codec repeats unchanged blocks exactly, which a MAD would call 0
    return {"temporal_std": float(np.median([np.std(d) for d in diffs]) / np.sqrt(2)),
            "temporal_spectrum_slope": float(np.median([spectrum_slope(d) for d in diffs]))}


def vignetting(grey: np.ndarray, blocks: tuple[int, int] = (16, 12)) -> dict:
    """Low-order radial fit of the background ``I(r) = a (1 + b r^2 + c r^4)`` with r = 1 at the
    image corner, on block means (``blocks`` (nx, ny); no blur, whose borders would bias the
    corners); ``corner_falloff`` = 1 - I(1) / I(0)."""
    g = cv2.resize(np.asarray(grey, np.float32), blocks, interpolation=cv2.INTER_AREA)
    h, w = np.asarray(grey).shape
    ys, xs = np.mgrid[0:blocks[1], 0:blocks[0]].astype(np.float64)
    u, v = (xs + 0.5) * w / blocks[0] - 0.5, (ys + 0.5) * h / blocks[1] - 0.5
    r2 = (((u - (w - 1) / 2) / (w / 2)) ** 2 + ((v - (h - 1) / 2) / (h / 2)) ** 2) / 2
    a = np.column_stack([np.ones(r2.size), r2.ravel(), r2.ravel() ** 2])
    c = np.linalg.lstsq(a, g.ravel().astype(np.float64), rcond=None)[0]
    return {"background_mean": float(g.mean()), "corner_falloff": float(1 - c.sum() / c[0]),
            "r2_coef": float(c[1] / c[0]), "r4_coef": float(c[2] / c[0])}


def cap_slopes(shape: tuple[int, int], centre, radius_px: float, mm_per_px: float, edge: float = 0.85):
    """Mask (H, W) bool of ``edge`` x the contact disc and the ball's slopes gx, gy (mm/mm) there."""
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    x, y = (xs - centre[0]) * mm_per_px, (ys - centre[1]) * mm_per_px
    m = x**2 + y**2 < (edge * radius_px * mm_per_px) ** 2
    h = np.sqrt(BALL_R_MM**2 - x[m] ** 2 - y[m] ** 2)
    return m, -x[m] / h, -y[m] / h


def ball_press(press: np.ndarray, background: np.ndarray, centre, radius_px: float,
               mm_per_px: float = SCALE_MM) -> dict:
    """Grey ``press`` and ``background`` (H, W) of a 2 mm ball whose contact circle is
    (``centre`` (u, v), ``radius_px``): ``contrast_per_slope`` (grey levels per unit slope, the
    least-squares gain of the change on the cap's slopes), ``r2`` of that fit, and
    ``imprint_radius_ratio`` (radius of the region where the change exceeds a quarter of its
    99th percentile, over the labelled contact radius: > 1 when the gel drapes past the contact)."""
    diff = np.asarray(press, np.float32) - np.asarray(background, np.float32)
    m, gx, gy = cap_slopes(diff.shape, centre, radius_px, mm_per_px)
    a = np.column_stack([gx, gy, np.ones_like(gx)])
    c = np.linalg.lstsq(a, diff[m], rcond=None)[0]
    r2 = 1 - np.var(diff[m] - a @ c) / max(np.var(diff[m]), 1e-12)
    mag = np.abs(cv2.GaussianBlur(diff, (0, 0), 1.0))
    ys, xs = np.mgrid[0:diff.shape[0], 0:diff.shape[1]]
    near = np.hypot(xs - centre[0], ys - centre[1]) < 2.5 * radius_px  # this press, not the gel edge
    area = float(np.sum(near & (mag > 0.25 * np.percentile(mag[near], 99))))
    return {"contrast_per_slope": float(np.hypot(c[0], c[1])), "fit_r2": float(r2),
            "imprint_radius_ratio": float(np.sqrt(area / np.pi) / radius_px)}


def markers(grey: np.ndarray, mm_per_px: float = SCALE_MM, *, k: float = 4.0) -> dict:
    """Dark printed markers in a grey gel frame (H, W). The gel's level is a median filter over
    about two marker spacings (robust while markers cover under half the area); a marker is a
    component darker than ``k`` robust sigmas of the residual, of 2-200 px. Returns
    ``marker_density_per_cm2``, ``marker_diameter_mm`` (disc of the area darker than half the
    marker's depth), ``marker_spacing_mm`` (median nearest neighbour) and ``marker_contrast``
    (depth below the gel's level after a 0.7 px blur, grey levels); medians over the markers."""
    g = np.asarray(grey, np.float32)
    bg = cv2.medianBlur(np.clip(g, 0, 255).astype(np.uint8), 21).astype(np.float32)
    hp = cv2.GaussianBlur(g - bg, (0, 0), 0.7)
    up = hp[hp > 0]  # the gel's own noise: the bright side, which markers (dark) do not reach
    sigma = float(np.median(up)) / 0.6745 if up.size else 0.0
    mask = (hp < -k * max(sigma, 0.3)).astype(np.uint8)
    _, lab, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero((area >= 2) & (area <= 200)) + 1
    if len(keep) < 3:
        return {"marker_density_per_cm2": 0.0,
                "marker_diameter_mm": 0.0, "marker_spacing_mm": 0.0, "marker_contrast": 0.0}
    depth, half = [], []
    for i in keep:
        v = hp[lab == i]
        depth.append(-v.min())
        half.append(np.sum(v < 0.5 * v.min()))
    pts = cent[keep]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    np.fill_diagonal(d, np.inf)
    cm2 = g.size * (mm_per_px / 10.0) ** 2
    return {"marker_density_per_cm2": float(len(keep) / cm2),
            "marker_diameter_mm": float(np.median(2 * np.sqrt(np.array(half) / np.pi)) * mm_per_px),
            "marker_spacing_mm": float(np.median(d.min(axis=1)) * mm_per_px),
            "marker_contrast": float(np.median(depth))}


def close_markers(grey: np.ndarray, size_px: int = 9) -> np.ndarray:
    """Grey closing that removes dark markers (so noise and vignetting see the gel itself)."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size_px, size_px))
    return cv2.morphologyEx(np.asarray(grey, np.float32), cv2.MORPH_CLOSE, k)


# -- simulated frames -------------------------------------------------------------------------
def ball_texture(radius_px: float, mm_per_px: float = SCALE_MM):
    """``TextureImage`` of the 2 mm ball's spherical cap whose contact circle has ``radius_px``
    (at ``mm_per_px``): channels (height mm inside the contact, inside mask)."""
    from eval.sim.textures import TextureImage

    a = radius_px * mm_per_px
    n = int(2 * BALL_R_MM / mm_per_px) + 9
    c = (n - 1) / 2
    ys, xs = np.mgrid[0:n, 0:n]
    r2 = ((xs - c) ** 2 + (ys - c) ** 2) * mm_per_px**2
    cap = np.sqrt(np.maximum(BALL_R_MM**2 - r2, 0)) - np.sqrt(BALL_R_MM**2 - a**2)
    inside = (cap > 0).astype(np.float32)
    img = np.dstack([np.maximum(cap, 0) * inside, inside]).astype(np.float32)
    return TextureImage(img, mm_per_px, (-c * mm_per_px, -c * mm_per_px))


def _renderer(gel, geometry, texture, seed: int, **kwargs):
    from eval.sim.tactile import make_tactile_renderer

    extra = {} if gel == "default" else {"gel": gel}
    return make_tactile_renderer("shader", geometry=geometry, texture=texture,
                                 rng=np.random.default_rng(seed), **extra, **kwargs)


def sim_ball_presses(gel, presses, *, seed: int = 0) -> list[dict]:
    """:func:`ball_press` on frames rendered with gel ``gel`` ('default', 'real' or a profile).
    ``presses``: (shape (H, W), centre (u, v) px, contact radius px) at ``SCALE_MM``."""
    from eval.sim.geometry import TactileGeometry

    out = []
    for i, (shape, centre, radius) in enumerate(presses):
        geo = TactileGeometry(height=int(shape[0]), width=int(shape[1]), mm_per_px=SCALE_MM)
        r = _renderer(gel, geo, ball_texture(radius), seed + i, indent_mm=0.0)
        q = np.array([(centre[0] - (shape[1] - 1) / 2) * SCALE_MM,
                      (centre[1] - (shape[0] - 1) / 2) * SCALE_MM, 0.0])
        press = r.render(q=q, shear_mm=np.zeros(2)).astype(np.float32)
        rest = r.render(q=np.array([100.0, 100.0, 0.0]), shear_mm=np.zeros(2)).astype(np.float32)
        out.append(ball_press(press, rest, centre, radius))
    return out


def sim_gel_frames(gel, *, markers: bool, frames: int = 3, seed: int = 0,
                   height: int = 160, width: int = 120) -> list[np.ndarray]:
    """Consecutive no-contact grey frames (H, W) float32 of the simulator's default window."""
    from eval.sim.geometry import TactileGeometry

    geo = TactileGeometry(height=height, width=width, mm_per_px=SCALE_MM, markers=markers)
    r = _renderer(gel, geo, ball_texture(5.0), seed)
    far = np.array([100.0, 100.0, 0.0])
    return [r.render(q=far, shear_mm=np.zeros(2)).astype(np.float32) for _ in range(frames)]


def sim_statistics(gel, presses, *, seed: int = 0) -> dict[str, list[float]]:
    """Every statistic of this module on frames rendered with ``gel``: name -> values."""
    stats: dict[str, list[float]] = {}
    for rec in sim_ball_presses(gel, presses, seed=seed):
        for k, v in rec.items():
            stats.setdefault(k, []).append(v)
    plain = sim_gel_frames(gel, markers=False, seed=seed)
    for rec in (spatial_noise(plain[0]), temporal_noise(plain), vignetting(plain[0]),
                markers(sim_gel_frames(gel, markers=True, frames=1, seed=seed)[0])):
        for k, v in rec.items():
            stats.setdefault(k, []).append(v)
    return stats


# -- real frames (../shared/data/real; README there) --------------------------------------------
#: mm per pixel at the recorded size. Ball press: its label; GelSight Mini at 320x240: about
#: 18.6 x 14.3 mm of gel (tests' ``mini_sensor``: 0.12 at 160x120); the camera_slip lab GelSight
#: at 640x480: assumed the ball press's sensor family (the folder importer's default 0.0295).
REAL_MM_PER_PX = {"gelsight_ball_press": 0.0295, "gelsight_mini_slip": 0.06,
                  "gelsight_camera_slip": 0.0295}


def read_video(path, limit: int | None = None) -> list[np.ndarray]:
    """Frames (H, W, 3) uint8 BGR of a video file (the first ``limit``)."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while limit is None or len(frames) < limit:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def quiet_run(greys: list[np.ndarray], *, start: int = 1, still: float = 0.6) -> list[np.ndarray]:
    """The longest run of consecutive frames from ``start`` whose mean absolute change from frame
    to frame stays below ``still`` grey levels (before contact; frame 0 of the Mini videos is an
    exposure transient)."""
    best, cur = [], [greys[start]]
    for a, b in zip(greys[start:-1], greys[start + 1:]):
        if float(np.abs(b - a).mean()) < still:
            cur.append(b)
        else:
            best, cur = max(best, cur, key=len), [b]
    return max(best, cur, key=len)


def _add(stats: dict, rec: dict, source: str) -> None:
    for k, v in rec.items():
        stats.setdefault(k, []).append((source, float(v)))


def real_ball(folder) -> tuple[dict, list]:
    """Statistics of ``gelsight_ball_press`` and its presses as (shape, centre, radius) at SCALE_MM."""
    from pathlib import Path

    d = np.load(Path(folder) / "subset.npz")
    s = REAL_MM_PER_PX["gelsight_ball_press"]
    f = s / SCALE_MM
    f0 = grey_at_scale(d["f0"], s)
    stats: dict = {}
    _add(stats, spatial_noise(f0), "ball_f0")
    _add(stats, vignetting(f0), "ball_f0")
    presses = []
    for i, (img, c, r) in enumerate(zip(d["imgs"], d["touch_center"], d["touch_radius"])):
        centre, radius = (np.asarray(c, float) + 0.5) * f - 0.5, float(r) * f
        _add(stats, ball_press(grey_at_scale(img, s), f0, centre, radius), f"ball_press_{i}")
        presses.append((f0.shape, tuple(centre), radius))
    return stats, presses


def real_mini(folder) -> dict:
    """Noise, vignetting and markers of the GelSight Mini videos before contact."""
    from pathlib import Path

    stats: dict = {}
    for path in sorted(Path(folder).glob("*/camera_*.avi")):
        src = f"mini_{path.parent.name}_{path.stem}"
        greys = [grey_at_scale(x, REAL_MM_PER_PX["gelsight_mini_slip"]) for x in read_video(path, 15)]
        run = quiet_run(greys)
        if len(run) >= 3:
            _add(stats, temporal_noise(run), src)
        gel = close_markers(run[0])
        # the closing leaves structure around each marker: pattern_std comes from marker-free gels
        _add(stats, {k: v for k, v in spatial_noise(gel).items() if k != "pattern_std"}, src)
        _add(stats, vignetting(gel), src)
        _add(stats, markers(run[0]), src)
    return stats


def real_camera_slip(folder) -> dict:
    """Vignetting and markers of each ``gelsight_camera_slip`` grasp's first gel frame."""
    from pathlib import Path

    stats: dict = {}
    for grasp in sorted(p for p in Path(folder).iterdir() if p.is_dir()):
        files = sorted(grasp.glob("gelsight_img*.jpg"))
        if files:
            g = grey_at_scale(cv2.imread(str(files[0])), REAL_MM_PER_PX["gelsight_camera_slip"])
            _add(stats, vignetting(close_markers(g)), f"slip_{grasp.name[-6:]}")
            _add(stats, markers(g), f"slip_{grasp.name[-6:]}")
    return stats


def real_statistics(root) -> tuple[dict[str, list[tuple[str, float]]], list]:
    """name -> [(source, value)] over the real samples under ``root`` that exist, and the ball
    presses (for rendering the same presses); empty where the data is absent."""
    from pathlib import Path

    root, stats, presses = Path(root), {}, []
    if (root / "gelsight_ball_press" / "subset.npz").is_file():
        part, presses = real_ball(root / "gelsight_ball_press")
        for k, v in part.items():
            stats.setdefault(k, []).extend(v)
    for name, fn in (("gelsight_mini_slip", real_mini), ("gelsight_camera_slip", real_camera_slip)):
        if (root / name).is_dir():
            for k, v in fn(root / name).items():
                stats.setdefault(k, []).extend(v)
    return stats, presses


def summary(values) -> dict:
    """n / min / median / max of values, or of (source, value) pairs; for pairs also
    ``sensor_median``, the median of each sensor's median (source prefix before the first '_'),
    so the sensor with the most samples does not decide alone."""
    pairs = [x if isinstance(x, tuple) else ("sim", x) for x in values]
    v = np.array([x[1] for x in pairs], float)
    if v.size == 0:
        return {"n": 0}
    out = {"n": int(v.size), "min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}
    by: dict[str, list[float]] = {}
    for src, x in pairs:
        by.setdefault(src.split("_")[0], []).append(x)
    out["sensor_median"] = float(np.median([np.median(x) for x in by.values()]))
    return out
