"""Smoke test of bench/build_speed.py: per-grasp builds with DGML's step graph reused or traced."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

from conftest import simulate_combined

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

BENCH = Path(__file__).resolve().parents[1] / "bench" / "build_speed.py"


def test_build_bench_reuses_the_graph_and_traces_it_again_in_the_baseline(tmp_path, capsys):
    from dgml.onnx_export import EXPORTS

    data = simulate_combined(tmp_path / "tiny", ["tape_a"], 8)
    out = tmp_path / "build.json"
    before = EXPORTS.exports
    runpy.run_path(str(BENCH))["main"]([str(data), "--builds", "2", "--out", str(out)])
    res = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == res
    assert res["reused"]["n"] == res["traced"]["n"] == 2
    assert res["reused"]["median_s"] > 0 and res["ratio"] > 0
    # the first build and each of the two traced ones export; the reused ones do not
    assert EXPORTS.exports - before in (2, 3)   # 2 when an earlier test left the graph cached
