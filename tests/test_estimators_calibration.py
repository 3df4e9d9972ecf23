"""Covariance models: fit on residuals, JSON round trip, physical floor, shipped defaults."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import calibration as cal
from estimators.errors import EstimatorError
from fusion.types import Measurement


def _synthetic(n=600, seed=0):
    """Residuals whose true variance is ``40 x claimed x (q / 10)^-1``: over-confident when
    ``q`` (e.g. inliers) is small."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(1, 100, n)
    v = rng.uniform(0.5, 2.0, (n, 3)) * 1e-2
    e = rng.normal(0, 1, (n, 3)) * np.sqrt(v * (40.0 * (q / 10) ** -1.0)[:, None])
    return e, v, [{"inliers": float(x)} for x in q]


def test_fit_recovers_the_log_variance_law_and_calibrates_held_out_data():
    e, v, sig = _synthetic()
    model = cal.fit(e, v, sig, names=("inliers",), estimator="t", ridge=0.0)
    coef = np.asarray(model.coef)
    assert np.allclose(coef[:, 1], -1.0, atol=0.15)
    assert np.allclose(coef[:, 0], np.log(40.0) + np.log(10.0), atol=0.4)
    e2, v2, sig2 = _synthetic(seed=1)
    raw = np.einsum("ni,ij->nij", v2, np.eye(3))
    s = np.array([model.scale(x) for x in sig2])
    before = cal.consistency(e2, raw)
    after = cal.consistency(e2, raw * s[:, :, None] * s[:, None, :])
    assert before["nees"] > 20 and before["coverage95"] < 0.6
    assert 2.4 < after["nees"] < 3.6 and 0.92 < after["coverage95"] < 0.98


def test_model_json_round_trip_and_bad_fields():
    e, v, sig = _synthetic()
    model = cal.fit(e, v, sig, names=("inliers",), estimator="optical_flow", floor_px=0.5,
                    marker_floor=0.1)
    text = cal.models_to_json({"optical_flow": model}, note="test")
    back = cal.models_from_json(text, where="t.json")["optical_flow"]
    assert back == model and back.to_dict() == json.loads(text)["models"]["optical_flow"]
    with pytest.raises(EstimatorError, match="unknown field"):
        cal.CovarianceModel.from_dict({"estimator": "x", "scale": 2})
    with pytest.raises(EstimatorError, match="3 rows"):
        cal.CovarianceModel(estimator="x", signals=("a",), coef=((0.0,),) * 3)
    with pytest.raises(EstimatorError, match="t.json"):
        cal.models_from_json("{}", where="t.json")


@pytest.mark.parametrize("name", ("sim", "gelsight"))
def test_shipped_defaults_load(name):
    models = cal.load_models(name)
    assert set(models) >= {"optical_flow", "tactile_slip", "tactile_markers", "tactile_icp"}
    assert all(m.floor_px > 0 for m in models.values())


@settings(max_examples=40, deadline=None)
@given(std=st.floats(1e-6, 10.0), mm_per_px=st.floats(0.01, 2.0), flagged=st.booleans())
def test_calibrated_std_never_below_the_floor(std, mm_per_px, flagged):
    floor = cal.Floor.from_sensor(mm_per_px=mm_per_px, radius_mm=10.0, floor_px=1.0)
    m = Measurement(mean=np.zeros(3), covariance=np.eye(3) * std**2, i0=0, i1=1, t0=0.0, t1=0.1,
                    source="t", health=("camera_occluded",) if flagged else ())
    model = cal.CovarianceModel(estimator="t", coef=((-20.0,), (-20.0,), (-20.0,)))  # shrinks a lot
    out = cal.calibrate(m, model, floor, healthy=True)
    assert np.sqrt(out.covariance[0, 0]) >= mm_per_px * (1 - 1e-9)
    assert np.sqrt(out.covariance[2, 2]) >= mm_per_px / 10.0 * (1 - 1e-9)
    assert out.extras["floor_mm"] == pytest.approx(mm_per_px)


def test_marker_floor_is_a_share_of_the_spacing():
    f = cal.Floor.from_sensor(mm_per_px=0.03, radius_mm=8.0, floor_px=1.0, marker_spacing_mm=1.0,
                              marker_floor=0.1)
    assert f.std[0] == pytest.approx(0.1) and f.std[2] == pytest.approx(0.1 / 8.0)


def test_match_coverage_holds_95_percent_of_heavy_tailed_errors():
    from eval.pipelines.calibrate_classical import calibrated, match_coverage

    rng = np.random.default_rng(3)
    n = 2000
    e = rng.standard_t(3, (n, 3)) * 0.1  # heavy tails
    data = {"residuals": e, "variances": np.full((n, 3), 0.01),
            "covariances": np.repeat(np.eye(3)[None] * 0.01, n, axis=0),
            "floor": np.full((n, 3), 1e-6), "signals": [{}] * n}
    model = cal.fit(e, data["variances"], data["signals"], names=(), estimator="t")
    before = cal.consistency(e, calibrated(data, model, 1.0))["coverage95"]
    after = cal.consistency(e, calibrated(data, match_coverage(model, data, 1.0), 1.0))["coverage95"]
    assert before < 0.9 and after == pytest.approx(0.95, abs=0.01)


@pytest.mark.slow
def test_calibrate_dataset_on_the_small_simulated_set(small_dataset, tmp_path):
    from eval.pipelines.calibrate_classical import calibrate_dataset

    models, record = calibrate_dataset(small_dataset, kinds=("tactile_slip",), sequences=1,
                                       floor_px=0.01, cache=tmp_path)
    again, _ = calibrate_dataset(small_dataset, kinds=("tactile_slip",), sequences=1,
                                 floor_px=0.01, cache=tmp_path)  # from the cache
    assert again == models and record["consistency"]["tactile_slip"]["test_steps"] > 50
    text = cal.models_to_json(models, **record)
    assert cal.models_from_json(text, where="x") == models


def test_simulated_sequences_get_the_simulator_calibration_unless_declared():
    meta = {"source": "sim", "sensor": {"camera": {"height": 8},
                                        "tactile": {"covariance_calibration": "gelsight"}}}
    out = cal.sensor_with_default(meta)
    assert out["camera"]["covariance_calibration"] == "sim"
    assert out["tactile"]["covariance_calibration"] == "gelsight"      # declared: kept
    assert "covariance_calibration" not in meta["sensor"]["camera"]       # input untouched
    real = cal.sensor_with_default({"source": "rosbag", "sensor": {"camera": {"height": 8}}})
    assert cal.default_for(real["camera"]) == "gelsight"
    assert cal.sensor_with_default({"source": "sim"}) == {}
