"""Ball-press depth calibration on synthetic sensors: multi-scale map, file format, data packs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import depth as dep
from estimators import depth_calibration as dc
from estimators.errors import EstimatorError

SHAPE, R_PX, S = (96, 128), 24.0, 0.05
MIX = np.array([[40.0, 5.0], [-10.0, 35.0], [-25.0, -30.0]])  # colour per (gx, gy)


def _vignette():
    """(H, W) light falloff: 0.6 at the corners, 1.0 in the middle."""
    v, u = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    return 1.0 - 0.4 * (((u - 64) / 64) ** 2 + ((v - 48) / 48) ** 2) / 2


def _render(center, light, s=S):
    """A sensor whose colour change is linear in the gradient and scales with the light."""
    _, gx, gy, _ = dep.sphere_cap(SHAPE, center, R_PX, ball_radius_mm=2.0, mm_per_px=s)
    img = light[..., None] * (150.0 + np.stack([gx, gy], -1) @ MIX.T)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _pack(path, centers, light):
    bg = (light[..., None] * np.full(SHAPE + (3,), 150.0) + 0.5).astype(np.uint8)
    np.savez(path, f0=bg, imgs=np.stack([_render(c, light, dc.MM_PER_PX) for c in centers]),
             touch_center=np.asarray(centers, float), touch_radius=np.full(len(centers), R_PX),
             idx=np.arange(len(centers)))
    return path


def _error(model, center, light):
    bg = (light[..., None] * np.full(SHAPE + (3,), 150.0) + 0.5).astype(np.uint8)
    z = dep.photometric_depth(_render(center, light), bg, model, mm_per_px=S, blur_px=0.0)
    true, _, _, inside = dep.sphere_cap(SHAPE, center, R_PX, ball_radius_mm=2.0, mm_per_px=S)
    return float(np.sqrt(np.mean((z[inside] - true[inside]) ** 2))), float(true.max())


def test_brightness_normalised_multiscale_map_inverts_a_vignetted_sensor():
    light = _vignette()
    bg = (light[..., None] * np.full(SHAPE + (3,), 150.0) + 0.5).astype(np.uint8)
    train = [(40, 40), (90, 60), (60, 30), (80, 45)]
    model = dep.fit_photometric([_render(c, light) for c in train], bg, train, [R_PX] * 4,
                                ball_radius_mm=2.0, mm_per_px=S, blur_px=0.0,
                                normalise="brightness", scales_mm=(0.2, 0.5), stride=2)
    assert model.coef.shape[0] == 1 + 9 + 45 + 18 and model.scales_mm == (0.2, 0.5)
    rmse, peak = _error(model, (64, 50), light)
    assert rmse < 0.1 * peak


def test_scales_need_the_pixel_size_and_normalise_is_checked():
    bg = np.full(SHAPE + (3,), 120, np.uint8)
    model = dep.PhotometricModel(coef=np.zeros((73, 2)), channels=3, scales_mm=(0.2, 0.5))
    with pytest.raises(EstimatorError, match="mm_per_px"):
        model.gradients(bg, bg)
    with pytest.raises(EstimatorError, match="normalise"):
        dep.PhotometricModel(coef=np.zeros((16, 2)), channels=3, normalise="ratio").gradients(bg, bg)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_normal_equations_solve_matches_lstsq(seed):
    """The scaled normal-equation solve agrees with numpy's SVD least squares."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(400, 12)) * rng.uniform(0.01, 100, 12)
    g = rng.normal(size=(400, 2))
    proto = dep.PhotometricModel(coef=np.zeros((0, 2)), channels=3)
    ours = dep.solve_photometric(proto, [(f[:150], g[:150]), (f[150:], g[150:])]).coef
    ref, *_ = np.linalg.lstsq(f, g, rcond=None)
    assert np.allclose(ours, ref, rtol=1e-6, atol=1e-9)


def test_json_round_trip_and_bad_files():
    model = dep.PhotometricModel(coef=np.arange(146.0).reshape(73, 2) / 7, channels=3,
                                 normalise="brightness", scales_mm=(0.2, 0.5))
    back = dc.model_from_json(dc.model_to_json(model, meta={"sensor": "test"}), where="x.json")
    assert back.scales_mm == model.scales_mm and back.normalise == "brightness"
    assert np.array_equal(back.coef, model.coef)
    with pytest.raises(EstimatorError, match="x.json: not JSON"):
        dc.model_from_json("{", where="x.json")
    with pytest.raises(EstimatorError, match="kind"):
        dc.model_from_json(json.dumps({"kind": "other"}), where="x.json")
    d = json.loads(dc.model_to_json(model, meta={}))
    with pytest.raises(EstimatorError, match="x.json: field 'scales_mm'"):
        dc.model_from_json(json.dumps({k: v for k, v in d.items() if k != "scales_mm"}), where="x.json")
    with pytest.raises(EstimatorError, match="field coef: expected an"):
        dc.model_from_json(json.dumps({**d, "coef": [1.0, 2.0]}), where="x.json")
    with pytest.raises(EstimatorError, match="no shipped depth calibration"):
        dc.load_photometric("nope")


def test_shipped_lab_calibration_loads():
    model = dc.load_photometric()
    assert model.channels == 3 and model.normalise == dc.SETTINGS["normalise"]
    assert model.scales_mm == dc.SETTINGS["scales_mm"] and np.isfinite(model.coef).all()


def test_leave_one_out_and_cli_on_a_synthetic_pack(tmp_path):
    light = _vignette()
    centers = [(40, 40), (90, 60), (60, 30), (80, 45), (64, 50)]
    path = _pack(tmp_path / "pack.npz", centers, light)
    pack = dc.load_datapack(path)  # half resolution, centres and radii rescaled
    assert pack["images"].shape[1:3] == (48, 64) and np.allclose(pack["centers"][0], (19.75, 19.75))
    assert pack["radii"][0] == R_PX / 2 and pack["mm_per_px"] == 2 * dc.MM_PER_PX
    rows = dc.leave_one_out(pack)
    assert [r["press"] for r in rows] == list(range(5))
    zero = rows[0]["zero_depth_rmse_mm"]  # same cap in every press
    # the 115-feature multi-scale map extrapolates poorly from 4 tiny presses (worst 0.072 of
    # 0.076 mm); the 16-feature per-pixel one inverts this linear sensor (<= 0.007 mm)
    assert np.mean([r["rmse_mm"] for r in rows]) < 0.5 * zero
    per_pixel = dc.leave_one_out(pack, settings={**dc.SETTINGS, "scales_mm": ()})
    assert max(r["rmse_mm"] for r in per_pixel) < 0.15 * zero
    out = tmp_path / "cal.json"
    dc.main([str(path), str(out)])
    assert dc.model_from_json(out.read_text(), where=str(out)).scales_mm == dc.SETTINGS["scales_mm"]


def test_bad_data_pack_names_the_file(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, f0=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(EstimatorError, match="bad.npz: expected a data pack"):
        dc.load_datapack(path)
