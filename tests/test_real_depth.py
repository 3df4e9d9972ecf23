"""Depth from the real GelSight ball presses against the spherical cap (skips without data).

Leave-one-out: the colour -> gradient map is fitted on 7 of the 8 presses and scored on the
eighth, for each press in turn (the press scored is never one the map saw). Numbers go to
``out/real/depth.json``; docs/depth.md has them per press.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimators import depth_calibration as dc
from conftest import real_data_dir
from tests_real_util import results_dir

PER_PIXEL = {"normalise": "difference", "scales_mm": (), "degree": 2, "blur_px": 1.0}


@pytest.fixture(scope="module")
def pack():
    root = real_data_dir()
    if root is None:
        pytest.skip("real data folder absent (set INHAND_REAL_DATA or provide ../shared/data/real)")
    return dc.load_datapack(root / "gelsight_ball_press" / "subset.npz")


def _summary(rows):
    keys = [k for k in rows[0] if k != "press"]
    return {"mean": {k: float(np.mean([r[k] for r in rows])) for k in keys},
            "max_rmse_mm": float(max(r["rmse_mm"] for r in rows)), "presses": rows}


@pytest.mark.real
def test_held_out_depth_error_inside_the_labelled_circle(pack):
    shipped = _summary(dc.leave_one_out(pack))
    per_pixel = _summary(dc.leave_one_out(pack, settings=PER_PIXEL))
    (results_dir() / "depth.json").write_text(json.dumps(
        {"shipped_settings": shipped, "per_pixel_difference": per_pixel}, indent=1))
    m = shipped["mean"]
    # measured (docs/depth.md): held-out rmse mean 0.150, max 0.220 mm on caps 1.0-1.4 mm deep,
    # against 0.257 / 0.398 for the per-pixel map; the 0.1 mm is not reached
    assert m["rmse_mm"] < 0.17 and shipped["max_rmse_mm"] < 0.25 and abs(m["bias_mm"]) < 0.05
    assert m["rmse_mm"] < 0.7 * per_pixel["mean"]["rmse_mm"]
    assert m["rmse_mm"] < 0.2 * m["zero_depth_rmse_mm"]
    # the labels' radii step by 2 px: one step moves the true cap by 0.11-0.26 mm rms (mean
    # 0.17), more than the remaining error; against the best cap within one step: 0.113
    assert m["label_step_mm"] > m["rmse_mm"] and m["rmse_within_step_mm"] < m["rmse_mm"]


@pytest.mark.real
def test_shipped_calibration_is_the_fit_on_all_presses(pack):
    """The shipped file reproduces from the data (same settings, all 8 presses)."""
    shipped = dc.load_photometric()
    refit = dc.fit_datapack(pack)
    assert shipped.scales_mm == refit.scales_mm and shipped.normalise == refit.normalise
    gx0, gy0 = shipped.gradients(pack["images"][0], pack["background"], mm_per_px=pack["mm_per_px"])
    gx1, gy1 = refit.gradients(pack["images"][0], pack["background"], mm_per_px=pack["mm_per_px"])
    assert np.allclose(gx0, gx1, atol=1e-6) and np.allclose(gy0, gy1, atol=1e-6)
    rows = [dc.score_press(pack, i, shipped) for i in range(len(pack["images"]))]
    # in-sample (the presses it was fitted on): smaller than the held-out error above
    assert np.mean([r["rmse_mm"] for r in rows]) < 0.15
