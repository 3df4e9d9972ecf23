"""Ball-press calibration of a GelSight colour -> gradient map: fit, held-out check, JSON file.

The standard GelSight procedure (Johnson & Adelson 2009; Taxim's calibration pack): press a ball
of known radius, label each contact circle, and learn colour -> gradient from the pixels whose
gradient the spherical cap gives. :func:`fit_datapack` fits :func:`estimators.depth.fit_photometric`
on a Taxim-style data pack (``subset.npz``: ``f0``, ``imgs``, ``touch_center``, ``touch_radius``);
:func:`leave_one_out` refits without each press in turn and scores the held-out press against its
cap, so the reported error is never on a press the map saw.

The shipped file ``estimators/calibration/depth_gelsight_lab.json`` is that fit on the 8 presses
of the lab GelSight of ``gelsight_ball_press`` (480x640 BGR frames, 0.0295 mm/px) at half
resolution (0.059 mm/px, 240x320): it applies to that sensor only. Other sensors (the simulated
one included) fit their own; nothing loads this file by default except :func:`load_photometric`.

Regenerate (``DATA`` = the real-data folder)::

    python -m estimators.depth_calibration DATA/gelsight_ball_press/subset.npz OUT.json
"""

from __future__ import annotations

from typing import cast

import argparse
import json
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from common.atomic import atomic_write_text
from estimators import depth as dep
from estimators.errors import EstimatorError

DEFAULT_NAME = "depth_gelsight_lab"
# Settings of the shipped lab-GelSight map (docs/depth.md has the measurements behind each):
# brightness-normalised colour differences (the lights' falloff divides out) plus the same at
# three blurs, 0.2 / 0.5 / 1.0 mm, so a saturated rim and the halo around a contact differ.
SETTINGS = {"normalise": "brightness", "scales_mm": (0.2, 0.5, 1.0), "degree": 2, "blur_px": 1.0}
BALL_RADIUS_MM, MM_PER_PX, DOWNSAMPLE = 2.0, 0.0295, 2  # gelsight_ball_press README
LABEL_STEP_PX = 2.0  # the pack's radii step by 2 px (59, 61, 63, ...) at full resolution


def load_datapack(path: Path | str, *, downsample: int = DOWNSAMPLE) -> dict:
    """Taxim data pack -> ``{"background", "images", "centers", "radii", "mm_per_px", "press"}``
    at ``1 / downsample`` resolution (area filter; centres and radii rescaled, px)."""
    path = Path(path)
    try:
        d = np.load(path)
        f0, imgs, centers, radii = d["f0"], d["imgs"], d["touch_center"], d["touch_radius"]
        press = d["idx"] if "idx" in d.files else np.arange(len(imgs))
    except (OSError, KeyError, ValueError) as exc:
        raise EstimatorError(f"{path}: expected a data pack with f0, imgs, touch_center, "
                             f"touch_radius ({exc})") from None
    if imgs.ndim != 4 or imgs.shape[1:] != f0.shape or len(centers) != len(imgs) != len(radii):
        raise EstimatorError(f"{path}: imgs {imgs.shape}, f0 {f0.shape}, {len(centers)} centres and "
                             f"{len(radii)} radii do not match")
    k = int(downsample)

    def small(img):
        return cv2.resize(img, None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA) if k > 1 else img

    return {"background": small(f0), "images": np.stack([small(i) for i in imgs]),
            "centers": (np.asarray(centers, float) + 0.5) / k - 0.5, "radii": np.asarray(radii, float) / k,
            "mm_per_px": MM_PER_PX * k, "press": np.asarray(press, int)}


def _split(settings: dict | None) -> tuple[dict, float]:
    cfg = dict(SETTINGS if settings is None else settings)
    return cfg, float(cast(float, cfg.pop("blur_px", 1.0)))


def _rows(pack: dict, settings: dict | None) -> tuple[dep.PhotometricModel, list, float]:
    """The settings' prototype model, every press's normal equations, and the blur."""
    cfg, blur = _split(settings)
    proto = dep.photometric_prototype(pack["background"], **cfg)
    rows = [dep.calibration_rows(img, pack["background"], proto, c, r, ball_radius_mm=BALL_RADIUS_MM,
                                 mm_per_px=pack["mm_per_px"], blur_px=blur)
            for img, c, r in zip(pack["images"], pack["centers"], pack["radii"])]
    return proto, [dep.normal_equations(r, target=proto.target) for r in rows], blur


def fit_datapack(pack: dict, *, only=None, settings: dict | None = None) -> dep.PhotometricModel:
    """Fit on the presses ``only`` (indices; all when None) of a :func:`load_datapack` dict."""
    proto, rows, _ = _rows(pack, settings)
    sel = range(len(rows)) if only is None else [int(i) for i in only]
    return dep.solve_normal(proto, [rows[i] for i in sel])


def score_press(pack: dict, i: int, model: dep.PhotometricModel, *, blur_px: float = 1.0) -> dict:
    """Depth error (mm) of press ``i`` inside its labelled circle against the spherical cap.

    Evaluation only (the estimate never sees the label): ``label_step_mm`` is how far the cap
    itself moves (rms) when the labelled radius changes by one step of the labels (2 px of the
    full-resolution frame), and ``rmse_within_step_mm`` the error against the best cap whose
    radius is within one such step: the ground truth is no finer than that."""
    s, c, r = pack["mm_per_px"], pack["centers"][i], pack["radii"][i]
    z = dep.photometric_depth(pack["images"][i], pack["background"], model, mm_per_px=s, blur_px=blur_px)
    true, _, _, inside = dep.sphere_cap(z.shape, c, r, ball_radius_mm=BALL_RADIUS_MM, mm_per_px=s)
    e = z[inside] - true[inside]
    step = LABEL_STEP_PX * MM_PER_PX / pack["mm_per_px"]  # one label step in this pack's pixels

    def rms_against(radius):
        other = dep.sphere_cap(z.shape, c, radius, ball_radius_mm=BALL_RADIUS_MM, mm_per_px=s)[0]
        return float(np.sqrt(np.mean((z[inside] - other[inside]) ** 2)))

    cap_up = dep.sphere_cap(z.shape, c, r + step, ball_radius_mm=BALL_RADIUS_MM, mm_per_px=s)[0]
    return {"press": int(pack["press"][i]), "rmse_mm": float(np.sqrt(np.mean(e**2))),
            "bias_mm": float(e.mean()), "shape_rmse_mm": float(np.std(e)),
            "peak_mm": float(z[inside].max()), "true_peak_mm": float(true.max()),
            "zero_depth_rmse_mm": float(np.sqrt(np.mean(true[inside] ** 2))),
            "label_step_mm": float(np.sqrt(np.mean((cap_up[inside] - true[inside]) ** 2))),
            "rmse_within_step_mm": min(rms_against(r + k * step / 4) for k in range(-4, 5))}


def leave_one_out(pack: dict, *, settings: dict | None = None) -> list[dict]:
    """Per press: fit on all the others, score the held-out one (:func:`score_press`)."""
    proto, rows, blur = _rows(pack, settings)
    n = len(rows)
    return [score_press(pack, i, dep.solve_normal(proto, [rows[j] for j in range(n) if j != i]),
                        blur_px=blur) for i in range(n)]


def model_to_json(model: dep.PhotometricModel, *, meta: dict) -> str:
    """The JSON text of a calibration file (``meta``: sensor, fit data, resolution)."""
    return json.dumps({"kind": "photometric_depth", "meta": meta, "channels": model.channels,
                       "degree": model.degree, "target": model.target, "normalise": model.normalise,
                       "scales_mm": list(model.scales_mm), "coef": np.asarray(model.coef).tolist()},
                      indent=1)


def model_from_json(text: str, *, where: str) -> dep.PhotometricModel:
    """Parse :func:`model_to_json` text; a clear error naming ``where`` and the field."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise EstimatorError(f"{where}: not JSON ({exc})") from None
    if not isinstance(d, dict) or d.get("kind") != "photometric_depth":
        raise EstimatorError(f"{where}: expected an object with kind 'photometric_depth'")
    try:
        coef = np.asarray(d["coef"], float)
        model = dep.PhotometricModel(coef=coef, channels=int(d["channels"]), degree=int(d["degree"]),
                                     target=str(d["target"]), normalise=str(d["normalise"]),
                                     scales_mm=tuple(float(s) for s in d["scales_mm"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise EstimatorError(f"{where}: field {exc} missing or malformed (channels, degree, target, "
                             f"normalise, scales_mm, coef)") from None
    if coef.ndim != 2 or coef.shape[1] != 2:
        raise EstimatorError(f"{where}: field coef: expected an (F, 2) array, got shape {coef.shape}")
    return model


def load_photometric(name: str = DEFAULT_NAME) -> dep.PhotometricModel:
    """The shipped calibration ``estimators/calibration/<name>.json`` (default: the lab
    GelSight of ``gelsight_ball_press``; apply it at 0.059 mm/px, 240x320 frames)."""
    where = f"estimators/calibration/{name}.json"
    try:
        text = (resources.files("estimators") / "calibration" / f"{name}.json").read_text()
    except (FileNotFoundError, OSError):
        raise EstimatorError(f"no shipped depth calibration {name!r} ({where})") from None
    return model_from_json(text, where=where)


def main(argv: list[str] | None = None) -> None:
    """Fit the shipped settings on a data pack and write the calibration file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datapack", type=Path)
    ap.add_argument("out", type=Path)
    args = ap.parse_args(argv)
    pack = load_datapack(args.datapack)
    meta = {"sensor": "lab GelSight of gelsight_ball_press (Taxim calibration pack), BGR 480x640",
            "fit": f"{len(pack['images'])} ball presses, ball radius {BALL_RADIUS_MM} mm",
            "mm_per_px": pack["mm_per_px"], "frame_hw": list(pack["background"].shape[:2]),
            "blur_px": SETTINGS["blur_px"]}
    atomic_write_text(args.out, model_to_json(fit_datapack(pack), meta=meta))


if __name__ == "__main__":
    main()
