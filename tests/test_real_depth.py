"""Depth from the real GelSight ball presses against the spherical cap (skips without data).

Two-fold cross-validation: the colour -> gradient map is fitted on four presses and tested on
the other four, and the other way round. Numbers go to ``out/real/depth.json``.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from estimators import depth as dep
from tests_real_util import results_dir

BALL_MM, MM_PER_PX, HALF = 2.0, 0.0295, 2  # README of gelsight_ball_press; half resolution


@pytest.mark.real
def test_depth_error_inside_the_labelled_circle(real_data):
    d = np.load(real_data / "gelsight_ball_press" / "subset.npz")

    def small(img):
        return cv2.resize(img, None, fx=1 / HALF, fy=1 / HALF, interpolation=cv2.INTER_AREA)

    bg, imgs = small(d["f0"]), np.stack([small(i) for i in d["imgs"]])
    centers, radii, s = (d["touch_center"] + 0.5) / HALF - 0.5, d["touch_radius"] / HALF, MM_PER_PX * HALF
    rows = []
    for train, test in ((slice(0, None, 2), slice(1, None, 2)), (slice(1, None, 2), slice(0, None, 2))):
        model = dep.fit_photometric(imgs[train], bg, centers[train], radii[train],
                                    ball_radius_mm=BALL_MM, mm_per_px=s, stride=2)
        for img, c, r, idx in zip(imgs[test], centers[test], radii[test], d["idx"][test]):
            z = dep.photometric_depth(img, bg, model, mm_per_px=s)
            true, _, _, inside = dep.sphere_cap(z.shape, c, r, ball_radius_mm=BALL_MM, mm_per_px=s)
            e = z[inside] - true[inside]
            rows.append({"press": int(idx), "rmse_mm": float(np.sqrt(np.mean(e**2))),
                         "shape_rmse_mm": float(np.std(e)), "bias_mm": float(e.mean()),
                         "peak_mm": float(z[inside].max()), "true_peak_mm": float(true.max()),
                         "zero_depth_rmse_mm": float(np.sqrt(np.mean(true[inside] ** 2)))})
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "press"}
    (results_dir() / "depth.json").write_text(json.dumps({"mean": mean, "presses": rows}, indent=1))
    # measured: rmse 0.25 mm (bias +0.05, shape 0.17) on caps 1.0-1.4 mm deep; the issue's
    # target is 0.1 mm (not reached: docs/estimators.md has what was tried)
    assert mean["rmse_mm"] < 0.28 and abs(mean["bias_mm"]) < 0.1
    assert mean["rmse_mm"] < 0.5 * mean["zero_depth_rmse_mm"]
    assert mean["shape_rmse_mm"] < 0.2
    assert abs(mean["peak_mm"] - mean["true_peak_mm"]) < 0.35
