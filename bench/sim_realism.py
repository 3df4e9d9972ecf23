"""How close the tactile backends come to real GelSight frames (``../shared/data/real``). Prints JSON.

1. Colour: HSV saturation percentiles and per-channel spread of real frames (the ball-press
   background and press, a slipping box with markers) and of simulated 3-channel frames.
2. Light fit: a linear photometric model per colour fitted on those presses (what the shader's
   ``lights="gelsight"`` option uses).
3. Ball press: ``gelsight_ball_press`` labels each press of a 2 mm steel ball with its contact
   circle (0.0295 mm/px), so its depth is known; each backend renders that spherical cap at the
   sensor's own size (480x640) and the change from the no-contact frame is correlated with the
   real one (3 channels, inside twice the contact radius). Caveat: Taxim's calibration pack was
   fitted on these very presses, so its score is a consistency check, not an independent test.
   The baseline in the same run is the real press against the real press shifted by a radius.
Run: ``OMP_NUM_THREADS=1 python bench/sim_realism.py [--real DIR]`` (skips what is absent).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import cv2
import numpy as np

from eval.sim.catalog import SimError, load_catalog
from eval.sim.config import preset
from eval.sim.geometry import TactileGeometry
from eval.sim.scene import _textures, geometries
from eval.sim.tactile import make_tactile_renderer
from eval.sim.textures import TextureImage

BALL_R_MM, PX_MM = 2.0, 0.0295


def _colour(rgb: np.ndarray) -> dict:
    sat = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)[..., 1]
    p50, p95 = np.percentile(sat, [50, 95])
    return {"saturation_p50": float(p50), "saturation_p95": float(p95),
            "channel_std": [round(float(v), 1) for v in rgb.reshape(-1, 3).std(0)]}


def _sim_colours(objects: list[str]) -> dict:
    cfg = preset("paper")
    _, tac_g = geometries(cfg)
    geo = TactileGeometry(channels=3)
    out = {}
    for name in objects:
        _, hgt, _ = _textures(load_catalog()[name], cfg.camera.texture_res_mm, tac_g.mm_per_px)
        for label, backend, options in (("shader", "shader", {}), ("shader_gelsight", "shader", {"lights": "gelsight"}),
                                        ("taxim", "taxim", {})):
            try:
                r = make_tactile_renderer(backend, geometry=geo, texture=hgt, rng=np.random.default_rng(0), **options)
            except SimError as exc:
                out[f"{label}_{name}"] = {"available": False, "reason": str(exc)}
                continue
            out[f"{label}_{name}"] = _colour(r.render(q=np.zeros(3), shear_mm=np.zeros(2)))
    return out


def _ball(radius_px: float) -> tuple[TextureImage, float]:
    """Spherical cap of the ball whose contact circle has ``radius_px``, and its depth (mm)."""
    a = radius_px * PX_MM
    depth = BALL_R_MM - np.sqrt(BALL_R_MM**2 - a**2)
    n = int(2 * BALL_R_MM / PX_MM) + 9
    c = (n - 1) / 2
    ys, xs = np.mgrid[0:n, 0:n]
    r2 = ((xs - c) ** 2 + (ys - c) ** 2) * PX_MM**2
    cap = np.sqrt(np.maximum(BALL_R_MM**2 - r2, 0)) - (BALL_R_MM - depth)  # > 0 inside the contact
    inside = (cap > 0).astype(np.float32)
    img = np.dstack([np.maximum(cap, 0) * inside, inside]).astype(np.float32)
    return TextureImage(img, PX_MM, (-c * PX_MM, -c * PX_MM)), float(depth)


def _corr(a: np.ndarray, b: np.ndarray, centre, radius: float) -> float:
    (u, v), r = np.round(centre).astype(int), int(2 * radius)
    win = (slice(max(v - r, 0), v + r), slice(max(u - r, 0), u + r))
    return float(np.corrcoef(a[win].ravel(), b[win].ravel())[0, 1])


def _cap_slopes(shape, centre, radius_px: float):
    """Mask (H, W) bool of 85 % of the contact disc and the ball's slopes gx, gy there."""
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    x, y = (xs - centre[0]) * PX_MM, (ys - centre[1]) * PX_MM
    m = x**2 + y**2 < (0.85 * radius_px * PX_MM) ** 2
    h = np.sqrt(BALL_R_MM**2 - x[m] ** 2 - y[m] ** 2)
    return m, -x[m] / h, -y[m] / h


def _light_fit(folder: Path) -> dict:
    """Per colour, least squares of the change from f0 on the ball's slopes: I = bg - g (gx cos a
    + gy sin a) + c; azimuth a (deg, image axes), gain g (grey levels per unit slope), R^2."""
    d = np.load(folder / "subset.npz")
    f0 = d["f0"][..., ::-1].astype(np.float32)
    az, gain, r2 = [], [], []
    for img, centre, radius in zip(d["imgs"], d["touch_center"], d["touch_radius"]):
        diff = img[..., ::-1].astype(np.float32) - f0
        m, gx, gy = _cap_slopes(diff.shape[:2], centre, float(radius))
        a = np.column_stack([gx, gy, np.ones_like(gx)])
        coef = [np.linalg.lstsq(a, diff[..., k][m], rcond=None)[0] for k in range(3)]
        az.append([np.arctan2(-c[1], -c[0]) for c in coef])
        gain.append([np.hypot(c[0], c[1]) for c in coef])
        r2.append([1 - np.var(diff[..., k][m] - a @ c) / np.var(diff[..., k][m]) for k, c in enumerate(coef)])
    az = np.array(az)
    mean_az = np.degrees(np.arctan2(np.sin(az).mean(0), np.cos(az).mean(0)))
    return {"presses": len(az), "azimuth_deg_rgb": [round(float(v), 1) for v in mean_az],
            "gain_per_slope_rgb": [round(float(v), 1) for v in np.mean(gain, 0)],
            "r2_rgb": [round(float(v), 3) for v in np.mean(r2, 0)],
            "background_rgb": [round(float(v), 1) for v in f0.reshape(-1, 3).mean(0)]}


def _no_contact(r) -> np.ndarray:
    """(H, W, 3) float32 frame of the empty window."""
    if r.name == "taxim":  # nothing to press: Taxim's own background (its processed real f0)
        far = np.full((1, r.g.height, r.g.width), 2.0, np.float32)
        return 255 * np.asarray(r.sim.render(far, with_shadow=False, press_depth=None), np.float32)[0]
    return r.render(q=np.array([100.0, 100.0, 0.0]), shear_mm=np.zeros(2)).astype(np.float32)


def _ball_press(folder: Path, backend: str, count: int, **options) -> dict:
    d = np.load(folder / "subset.npz")
    f0 = d["f0"][..., ::-1].astype(np.float32)  # stored BGR
    geo = TactileGeometry(height=480, width=640, mm_per_px=PX_MM, channels=3)
    scores, base = [], []
    for img, centre, radius in list(zip(d["imgs"], d["touch_center"], d["touch_radius"]))[:count]:
        real = img[..., ::-1].astype(np.float32) - f0
        tex, depth = _ball(float(radius))
        q = np.array([(centre[0] - 319.5) * PX_MM, (centre[1] - 239.5) * PX_MM, 0.0])
        # The cap is the whole indentation: no extra step at the contact edge for the shader.
        opts = {"press_depth_mm": depth, "batch_size": 1} if backend == "taxim" else {"indent_mm": 0.0}
        r = make_tactile_renderer(backend, geometry=geo, texture=tex, rng=np.random.default_rng(0),
                                  noise_std=0.0, **opts, **options)
        sim = r.render(q=q, shear_mm=np.zeros(2)).astype(np.float32) - _no_contact(r)
        scores.append(_corr(real, sim, centre, radius))
        base.append(_corr(real, np.roll(real, int(radius), axis=1), centre, radius))
    return {"presses": len(scores), "corr_with_real_mean": round(float(np.mean(scores)), 3),
            "corr_per_press": [round(s, 3) for s in scores],
            "baseline_real_vs_real_shifted_by_radius": round(float(np.mean(base)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--real", type=Path, default=Path(os.environ.get("INHAND_REAL_DATA", "../shared/data/real")))
    ap.add_argument("--presses", type=int, default=4)
    args = ap.parse_args()
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    result: dict = {"real_dir": str(args.real), "colour": {}, "ball_press": {}}
    ball = args.real / "gelsight_ball_press"
    if ball.is_dir():
        d = np.load(ball / "subset.npz")
        result["colour"]["real_ball_background"] = _colour(d["f0"][..., ::-1])
        result["colour"]["real_ball_press_00"] = _colour(d["imgs"][0][..., ::-1])
    slip = sorted((args.real / "gelsight_camera_slip").glob("*/gelsight_img*.jpg"))
    if slip:
        result["colour"]["real_box_markers"] = _colour(cv2.imread(str(slip[0]))[..., ::-1])
    result["colour"].update(_sim_colours(["tape_a", "box_a"]))
    if ball.is_dir():
        result["light_fit"] = _light_fit(ball)
        for label, backend, options in (("shader", "shader", {}), ("shader_gelsight", "shader", {"lights": "gelsight"}),
                                        ("taxim", "taxim", {})):
            try:
                result["ball_press"][label] = _ball_press(ball, backend, args.presses, **options)
            except SimError as exc:
                result["ball_press"][label] = {"available": False, "reason": str(exc)}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
