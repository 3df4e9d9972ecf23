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
4. Gel statistics (``eval.sim.realism``; grey at 0.15 mm/px) for the default renderer, the
   ``real`` gel profile (``eval.sim.gel``) and the real samples: contrast per unit slope and
   imprint size of the ball presses, spatial and temporal noise and their spectrum slopes,
   vignetting, marker density / size / spacing / contrast.
5. The classical tactile estimators' quality signals (``eval.sim.realism_signals``: texture SNR,
   relief, marker count, inlier share, claimed std, health; error on simulated frames) on real
   contact frames and on simulated grasps of each gel, and whether each simulated median lies
   inside the real 10-90 % range.
``--fit`` re-fits the ``real`` profile to the real medians and prints it; ``--out DIR`` writes
``sim_realism.json`` and ``sim_realism.png`` (sample frames and the statistics side by side).
Run: ``OMP_NUM_THREADS=1 python bench/sim_realism.py [--real DIR] [--out DIR] [--photometric]``
(skips what is absent; ``--photometric`` adds sections 1-3).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from common.atomic import atomic_write_text
from eval.sim import gel, realism
from eval.sim import realism_signals as signals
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


def _photometric(args) -> dict:
    """Sections 1-3 of the module docstring."""
    result: dict = {"colour": {}, "ball_press": {}}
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
    return result


#: presses rendered when the real ball press is absent: one 1.8 mm contact at the centre
_FALLBACK_PRESSES = [((94, 126), (62.5, 46.5), 12.0)]


def _statistics(real_root: Path, gels) -> tuple[dict, list]:
    """statistic -> {gel: summary, ..., "real_samples": summary with sources}; and the presses used."""
    real, presses = realism.real_statistics(real_root)
    presses = presses or _FALLBACK_PRESSES
    table: dict = {}
    for g in gels:
        for k, v in realism.sim_statistics(g, presses).items():
            table.setdefault(k, {})[g] = realism.summary(v)
    for k, v in real.items():
        table.setdefault(k, {})["real_samples"] = dict(realism.summary(v), sources={s: round(x, 4) for s, x in v})
    return table, presses


def _signals(real_root: Path, gels, args) -> dict:
    groups = {}
    if real_root.is_dir():
        for name, seqs in (("real_markers", signals.real_sequences(real_root, mini_frames=args.mini_frames)),
                           ("real_markerless", signals.real_markerless(real_root))):
            if seqs:
                groups[name] = [(n, f, m, None) for n, f, m in seqs]
    for g in gels:
        for markers in (True, False):
            sims = signals.sim_sequences(g, objects=args.objects, steps=args.steps, markers=markers)
            groups[f"sim_{g}" + ("_markers" if markers else "")] = [
                (n, s.tactile, s.meta["sensor"], s.ground_truth) for n, s in sims]
    # the real sensors' window as imported (160x120 landscape, 0.12 mm/px, 19 x 14 mm) instead
    # of the simulator's 24 x 18 mm: the claimed rotation std shrinks with the window's size
    sims = signals.sim_sequences("real", objects=args.objects, steps=args.steps, markers=True,
                                 height=120, width=160, mm_per_px=0.16)
    groups["sim_real_markers_real_window"] = [(n, s.tactile, s.meta["sensor"], s.ground_truth) for n, s in sims]
    report = signals.collect(groups)
    return {"per_group": report, "vs_real": signals.compare(report)}


def _figure(path: Path, table: dict, real_root: Path, gels) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = {f"sim {g}": realism.sim_gel_frames(g, markers=True, frames=1)[0] for g in gels}
    ball = real_root / "gelsight_ball_press" / "subset.npz"
    if ball.is_file():
        frames["real ball press"] = realism.grey_at_scale(np.load(ball)["imgs"][0], realism.REAL_MM_PER_PX["gelsight_ball_press"])
    slip = sorted((real_root / "gelsight_camera_slip").glob("*/gelsight_img*.jpg"))
    if slip:
        frames["real camera_slip gel"] = realism.grey_at_scale(cv2.imread(str(slip[0])), 0.0295)
    keys = [k for k in table if "real_samples" in table[k] and all(g in table[k] for g in gels)]
    fig = plt.figure(figsize=(14, 8))
    for i, (label, img) in enumerate(frames.items()):
        ax = fig.add_subplot(2, len(frames), i + 1)
        ax.imshow(img, cmap="gray", vmin=0, vmax=255)
        ax.set_title(label, fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(2, 1, 2)
    x = np.arange(len(keys))
    ref = [max(abs(table[k]["real_samples"]["sensor_median"]), 1e-9) for k in keys]
    for j, g in enumerate([*gels, "real_samples"]):
        med = "sensor_median" if g == "real_samples" else "median"
        vals = [table[k][g][med] / r for k, r in zip(keys, ref)]
        ax.bar(x + (j - 1) * 0.27, vals, 0.27, label={"real": "real profile"}.get(g, g))
    ax.set_xticks(x, keys, rotation=35, ha="right", fontsize=8)
    ax.set_yscale("symlog", linthresh=1)
    ax.set_ylabel("median / |real median|")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--real", type=Path, default=Path(os.environ.get("INHAND_REAL_DATA", "../shared/data/real")))
    ap.add_argument("--presses", type=int, default=4)
    ap.add_argument("--out", type=Path, default=None, help="write sim_realism.json and .png here")
    ap.add_argument("--photometric", action="store_true", help="add colour, light fit, ball correlation")
    ap.add_argument("--fit", action="store_true", help="re-fit the real profile and print it")
    ap.add_argument("--no-estimators", action="store_true", help="skip the estimators' signals")
    ap.add_argument("--objects", nargs="+", default=["tape_a", "box_a", "wood_block", "mustard_bottle",
                                                      "tape_b", "can_b"])
    ap.add_argument("--steps", type=int, default=20, help="steps of each simulated grasp")
    ap.add_argument("--mini-frames", type=int, default=30, help="contact frames per GelSight Mini video")
    args = ap.parse_args(argv)
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    gels = ("default", "real")
    result: dict = {"real_dir": str(args.real), "scale_mm_per_px": realism.SCALE_MM,
                    "profiles": {g: asdict(gel.profile(g)) for g in gels}}
    table, presses = _statistics(args.real, gels)
    result["statistics"] = table
    if args.fit:
        targets = {k: v["real_samples"]["sensor_median"] for k, v in table.items() if "real_samples" in v}
        fitted, got = gel.fit_profile(targets, presses)
        result["fit"] = {"profile": asdict(fitted), "statistics": got, "targets": targets}
    if not args.no_estimators:
        result["estimators"] = _signals(args.real, gels, args)
    if args.photometric:
        result.update(_photometric(args))
    text = json.dumps(result, indent=1)
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out / "sim_realism.json", text + "\n")
        _figure(args.out / "sim_realism.png", table, args.real, gels)
    return result


if __name__ == "__main__":
    main()
