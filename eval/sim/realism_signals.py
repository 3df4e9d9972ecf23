"""The classical tactile estimators' quality signals on real and on simulated contact frames.

Each estimator is built and run through its public entry points (``estimators.runner``) and
every per-step number it reports in ``Measurement.extras`` is kept by name, so renamed or added
signals show up without code here changing; derived: ``inlier_share`` (inliers / markers),
``std_x_mm`` / ``std_theta_deg`` (claimed standard deviations from the covariance) and, on
simulated frames, ``error_mm`` (translation error of the measured motion over its span).
Real frames are grey at 160x120 (the folder importer's default), as the estimators see them.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from eval.sim.realism import REAL_MM_PER_PX, grey_at_scale, quiet_run, read_video
from fusion import se2
from fusion.consistency import true_motion

KINDS = ("tactile_slip", "tactile_markers", "tactile_icp")
SIZE_WH = (160, 120)


def sensor(width: int, height: int, mm_per_px: float, markers: bool) -> dict:
    """``meta["sensor"]`` with a tactile section only (image axes along the hand axes)."""
    s = mm_per_px
    return {"tactile": {"height": height, "width": width, "channels": 1, "mm_per_px": s,
                        "markers": markers,
                        "hand_from_image": [[s, 0.0, -s * (width - 1) / 2], [0.0, s, -s * (height - 1) / 2]]}}


def _grey(frames, native_width: int) -> tuple[np.ndarray, float]:
    out = np.stack([cv2.resize(np.asarray(f, np.float32).mean(axis=2), SIZE_WH, interpolation=cv2.INTER_AREA)
                    for f in frames])
    return np.clip(np.round(out), 0, 255).astype(np.uint8), native_width / SIZE_WH[0]


def real_markerless(root: Path) -> list[tuple[str, np.ndarray, dict]]:
    """The marker-free real gel: ``gelsight_ball_press``'s no-contact frame and its 8 presses as
    one (9, 120, 160) 'sequence' (the motion between them means nothing; the per-frame signals
    (texture, relief) do)."""
    path = root / "gelsight_ball_press" / "subset.npz"
    if not path.is_file():
        return []
    d = np.load(path)
    frames, f = _grey([d["f0"], *d["imgs"]], d["f0"].shape[1])
    return [("ball_press", frames, sensor(*SIZE_WH, REAL_MM_PER_PX["gelsight_ball_press"] * f, False))]


def real_sequences(root: Path, *, mini_frames: int = 60) -> list[tuple[str, np.ndarray, dict]]:
    """(name, (T, 120, 160) uint8 grey frames in contact, sensor) of the real marker gels."""
    out = []
    for path in sorted((root / "gelsight_mini_slip").glob("*/camera_*.avi")):
        raw = read_video(path, 15 + mini_frames)
        greys = [grey_at_scale(x, REAL_MM_PER_PX["gelsight_mini_slip"]) for x in raw[:15]]
        start = 1 + len(quiet_run(greys))  # the first frame after the still, no-contact run
        frames, f = _grey(raw[start:start + mini_frames], raw[0].shape[1])
        out.append((f"mini/{path.parent.name}/{path.stem}", frames,
                    sensor(*SIZE_WH, REAL_MM_PER_PX["gelsight_mini_slip"] * f, True)))
    slip = root / "gelsight_camera_slip"
    for grasp in sorted(p for p in slip.iterdir() if p.is_dir()) if slip.is_dir() else []:
        files = sorted(grasp.glob("gelsight_img*.jpg"))
        if files:
            raw = [cv2.imread(str(p)) for p in files]
            frames, f = _grey(raw, raw[0].shape[1])
            out.append((f"camera_slip/{grasp.name}", frames,
                        sensor(*SIZE_WH, REAL_MM_PER_PX["gelsight_camera_slip"] * f, True)))
    return out


def sim_sequences(gel: str, *, objects, steps: int, markers: bool, seed: int = 0, **tactile):
    """(name, Sequence) of one combined-motion grasp per object with the ``gel`` profile in the
    simulator's default 160x120 one-channel window (``tactile``: other TactileConfig fields)."""
    from eval.sim.catalog import load_catalog
    from eval.sim.config import MotionConfig, preset
    from eval.sim.scene import simulate_sequence

    cfg = preset("small", markers=markers, **tactile, **({} if gel == "default" else {"gel": gel}))
    cfg = cfg.model_copy(update={"motion": MotionConfig(steps=steps)})
    cat = load_catalog()
    return [(f"sim_{gel}/{name}", simulate_sequence(spec=cat[name], kind="combined", index=0,
                                                    seed=np.random.SeedSequence([seed, i]), cfg=cfg))
            for i, name in enumerate(objects)]


def signals(kind: str, frames: np.ndarray, sensor_meta: dict, truth: np.ndarray | None = None
            ) -> list[dict[str, float]]:
    """Per-step signals of estimator ``kind`` over ``frames`` (T, H, W); see the module docstring."""
    from estimators.runner import build_classical, run

    _, ms = run(build_classical(kind, sensor_meta), stamps=np.arange(len(frames)) / 15.0, tactile=frames)
    out = []
    for m in ms:
        rec = {k: float(v) for k, v in m.extras.items() if np.isscalar(v)}
        cov = np.asarray(m.covariance)
        rec["std_x_mm"] = float(np.sqrt(cov[0, 0]))
        rec["std_theta_deg"] = float(np.rad2deg(np.sqrt(cov[2, 2])))
        if rec.get("markers"):
            rec["inlier_share"] = rec.get("inliers", 0.0) / rec["markers"]
            t = sensor_meta["tactile"]  # windows differ in size: compare markers per cm^2
            rec["markers_per_cm2"] = rec["markers"] / (t["height"] * t["width"] * (t["mm_per_px"] / 10) ** 2)
        if truth is not None:
            err = se2.between(true_motion(m, truth), np.asarray(m.mean))
            rec["error_mm"] = float(np.hypot(err[0], err[1]))
        out.append(rec)
    return out


def collect(groups: dict[str, list[tuple[str, np.ndarray, dict, np.ndarray | None]]]) -> dict:
    """group -> kind -> signal -> {n, p10, median, p90}; healthy steps only for the claimed std
    and the error (a lost step's std is the 'lost' constant, not a claim)."""
    report: dict = {}
    for group, seqs in groups.items():
        for kind in KINDS:
            steps = [r for _, frames, meta, truth in seqs for r in signals(kind, frames, meta, truth)]
            table: dict = {}
            names = sorted({k for r in steps for k in r})
            for k in names:
                healthy_only = k in ("std_x_mm", "std_theta_deg", "error_mm")
                v = np.array([r[k] for r in steps if k in r and (not healthy_only or r.get("health_ok", 1.0) > 0)])
                if v.size:
                    p10, med, p90 = np.percentile(v, [10, 50, 90])
                    table[k] = {"n": int(v.size), "p10": float(p10), "median": float(med), "p90": float(p90)}
            report.setdefault(group, {})[kind] = table
    return report


#: signals compared per real reference: the ball press is a set of frames, not a grasp, so only
#: its per-frame signals (texture, relief) mean something; its frames carry no markers
COMPARED = {"real_markers": ("texture_snr", "relief_mm", "markers_per_cm2", "inlier_share",
                             "std_x_mm", "std_theta_deg", "health_ok"),
            "real_markerless": ("texture_snr", "relief_mm", "health_ok")}


def compare(report: dict) -> dict:
    """For each simulated group (``sim_*``), kind and signal of ``COMPARED``: the sim median, the
    real p10 / median / p90, whether the median lies inside p10..p90 (``inside``) and its ratio
    to the real median. A group with ``_markers`` in its name compares with ``real_markers``
    (GelSight Mini, camera_slip), the others with ``real_markerless`` (the ball press)."""
    out: dict = {}
    for group, kinds in report.items():
        if not group.startswith("sim"):
            continue
        ref = "real_markers" if "_markers" in group else "real_markerless"
        real = report.get(ref, {})
        for kind, table in kinds.items():
            if ref == "real_markerless" and kind == "tactile_markers":
                continue
            for k in COMPARED[ref]:
                r, s = real.get(kind, {}).get(k), table.get(k)
                if r is None or s is None:
                    continue
                out.setdefault(group, {}).setdefault(kind, {})[k] = {
                    "reference": ref, "sim_median": s["median"], "real_p10": r["p10"],
                    "real_median": r["median"], "real_p90": r["p90"],
                    "inside": bool(r["p10"] <= s["median"] <= r["p90"]),
                    "ratio": float(s["median"] / r["median"]) if r["median"] else None}
    return out
