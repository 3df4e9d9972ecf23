"""Smoke test of bench/dgml_int8.py: int8 graphs beside the float one, timed and evaluated."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

from conftest import simulate_combined

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

BENCH = Path(__file__).resolve().parents[1] / "bench" / "dgml_int8.py"


def test_int8_bench_times_and_evaluates_against_the_float_graph(tmp_path, capsys):
    data = simulate_combined(tmp_path / "tiny", ["tape_a"], 25)
    out = tmp_path / "int8.json"
    runpy.run_path(str(BENCH))["main"]([str(data), "--calibration-split", "eval", "--eval-split", "eval",
                                        "--models", "shipped", "--rounds", "1", "--estimator-rounds", "1",
                                        "--out", str(out)])
    res = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == res
    graphs = {"float", "int8", "int8_float_lstm", "int8_first_conv_too"}
    for part in ("network", "estimator"):
        speed = res[part]["shipped"]
        assert set(speed) == graphs and speed["float"]["speedup_vs_float"] == 1.0
        assert all(v["cpu_median_ms"] > 0 for v in speed.values())
    acc = res["accuracy_shipped"]
    assert acc["grasps"] == 1 and acc["float"]["trans_mm"] > 0
    for k in graphs:
        assert acc[k]["windows"] >= 1 and acc[k]["window_nees"] > 0 and 0 <= acc[k]["window_coverage95"] <= 1
    for k in graphs - {"float"}:
        lo, hi = acc[k]["trans_mm_diff"]["ci95"]
        assert lo <= acc[k]["trans_mm_diff"]["mean"] <= hi
        # int8 moves the output, but by a fraction of the error, not by an order of it
        assert abs(acc[k]["trans_mm"] - acc["float"]["trans_mm"]) < 0.5 * acc["float"]["trans_mm"]
