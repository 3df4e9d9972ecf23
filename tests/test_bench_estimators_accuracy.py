"""Smoke test of bench/estimators_accuracy.py: per-grasp errors written, and ``--against`` pairs
a config variant with the default on the same grasps (a variant equal to the default moves
nothing; one that differs is reported per estimator that has the field)."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "estimators_accuracy.py"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from tests.conftest import simulate_combined

    return simulate_combined(tmp_path_factory.mktemp("sim") / "tiny", ["tape_a"], 25)


@pytest.mark.parametrize("value,same", [("1.5", True), ("0", False)])
def test_against_pairs_the_variant_with_the_default(tiny, tmp_path, capsys, value, same):
    bench = runpy.run_path(str(BENCH))
    out = tmp_path / "acc"
    bench["main"]([str(tiny), "--out", str(out), "--estimators", "optical_flow,tactile_icp",
                   "--against", f"direct_basin_px={value}"])
    res = json.loads((out / "results.json").read_text())
    assert json.loads(capsys.readouterr().out) == res["per_object"]
    assert (out / "errors.png").stat().st_size > 0 and (out / "config.json").exists()
    assert {(r["estimator"], r["variant"]) for r in res["rows"]} == {
        ("optical_flow", False), ("tactile_icp", False), ("tactile_icp", True)}
    pair = res["paired"]["tactile_icp"]
    assert res["paired"]["against"] == {"direct_basin_px": float(value)}
    assert pair["grasps"] == 1 and pair["ms_per_step_ratio"] > 0
    for key in ("acc_trans_mm", "acc_rot_deg"):
        lo, hi = pair[key]["ci95"]
        assert lo <= pair[key]["mean_diff"] <= hi
        if same:
            assert pair[key]["mean_diff"] == 0.0 and pair[key]["moved"] == 0


def test_against_must_be_field_equals_value():
    bench = runpy.run_path(str(BENCH))
    with pytest.raises(SystemExit, match="FIELD=VALUE"):
        bench["_against"](["direct_basin_px"])


def test_repeated_against_is_one_variant_with_every_field():
    bench = runpy.run_path(str(BENCH))
    assert bench["_against"]([]) is None
    assert bench["_against"](["direct_retry_jump=1.1", "direct_basin_px=0", "depth=photometric"]) == {
        "direct_retry_jump": 1.1, "direct_basin_px": 0, "depth": "photometric"}


def test_against_a_field_no_estimator_has_stops_before_running(tiny, tmp_path):
    bench = runpy.run_path(str(BENCH))
    with pytest.raises(SystemExit, match="no estimator of optical_flow has the config field direct_basin_px"):
        bench["main"]([str(tiny), "--out", str(tmp_path / "acc"), "--estimators", "optical_flow",
                       "--against", "direct_basin_px=0"])
    assert not (tmp_path / "acc").exists()


def test_config_fields_names_each_estimators_fields():
    from estimators.errors import EstimatorError
    from estimators.runner import config_fields

    assert "direct_basin_px" in config_fields("tactile_icp")
    assert "direct_basin_px" not in config_fields("optical_flow")
    assert config_fields("tactile_markers") == config_fields("tactile_slip")
    with pytest.raises(EstimatorError, match="unknown classical estimator"):
        config_fields("sonar")  # type: ignore[arg-type]
