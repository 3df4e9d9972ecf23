"""Smoke test of bench/stick_slip_speed.py: both cases timed per back-end, the ratio written."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_bench_times_both_cases_and_writes_json(tmp_path, capsys):
    bench = runpy.run_path(str(ROOT / "bench" / "stick_slip_speed.py"))
    out = tmp_path / "ss.json"
    assert bench["main"](["--steps", "20", "--rounds", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == res
    for backend in ("graph", "ekf"):
        assert set(res["runs"][backend]) == {"single", "stick_slip"}
        assert min(res["runs"][backend]["single"][0]["cpu_ms"].values()) > 0
        assert set(res["cpu_ratio_stick_slip_over_single"][backend]) == {"median", "p99"}
