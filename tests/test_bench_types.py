"""Smoke test of bench/types_speed.py: both trees timed, the ratio and the config written."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_bench_times_both_trees_and_writes_json(tmp_path, capsys):
    bench = runpy.run_path(str(ROOT / "bench" / "types_speed.py"))
    out = tmp_path / "types.json"
    assert bench["main"](["--baseline-src", str(ROOT), "--rounds", "2", "--number", "20",
                          "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == res
    for name in ("baseline", "current"):
        assert set(res[name]) == {"measurement", "chained"} and min(res[name].values()) > 0
    assert set(res["ratio"]) == {"measurement", "chained"}
    assert res["config"]["rounds"] == 2 and res["config"]["number"] == 20
