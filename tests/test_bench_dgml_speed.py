"""Smoke test of bench/dgml_speed.py: JSON with every streaming candidate beside the reference."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

pytest.importorskip("torch")

BENCH = Path(__file__).resolve().parents[1] / "bench" / "dgml_speed.py"


def test_speed_bench_prints_ratios_against_the_eager_reference(capsys):
    bench = runpy.run_path(str(BENCH))
    bench["main"](["--preset", "tiny", "--threads", "1", "--rounds", "1", "--steps", "3",
                   "--skip-training", "--settle", "0"])
    res = json.loads(capsys.readouterr().out)
    stream = res["streaming"]
    assert stream["reference_eager_no_grad"]["speedup_vs_reference"] == 1.0
    assert stream["fused_jit"]["max_abs_error"] < 1e-4
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        assert "onnxruntime" not in stream
    else:
        assert stream["onnxruntime"]["max_abs_error"] < 1e-4
    for v in stream.values():
        assert v["median_ms"] > 0 and v["p99_ms"] >= v["median_ms"]
