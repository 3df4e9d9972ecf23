"""Smoke test of bench/tracker_real.py on one tiny simulated grasp: the shipped estimators'
measurements through the three factory trackers, every figure present, JSON written atomically."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

pytest.importorskip("torch")

BENCH = Path(__file__).resolve().parents[1] / "bench" / "tracker_real.py"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """One textured grasp of about 25 steps: long enough for a DGML window (19 steps)."""
    from tests.conftest import simulate_combined

    return simulate_combined(tmp_path_factory.mktemp("sim") / "tiny", ["tape_a"], 25)


def test_trackers_timed_on_the_estimators_stream(tiny, tmp_path, capsys):
    bench = runpy.run_path(str(BENCH))
    out = tmp_path / "real.json"
    bench["main"](["--data", str(tiny), "--grasps", "tape_a_combined_00", "--far", "10",
                   "--out", str(out)])
    res = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == res
    g = res["grasps"]["tape_a_combined_00"]
    assert g["steps"] >= 25 and g["measurements"] > 3 * (g["steps"] - 1)   # three classical chains + DGML
    assert set(g["trackers"]) == {"graph", "graph_lag", "ekf"}
    for r in g["trackers"].values():
        assert 0 < r["cpu_ms"]["median"] <= r["cpu_ms"]["p99"] <= r["cpu_ms"]["max"]
        assert r["rejected_stale"] == 0 and r["accepted"] > 0
        assert r["cpu_median_ms_dgml_window_steps"] is not None   # a window ended
        assert all(0.0 <= v <= 1.0 for v in r["slowest_1pct"].values())
        assert r["ate_trans_mm"] >= 0 and r["ate_rot_deg"] >= 0
        assert r["since_contact_anees"] > 0 and 0.0 <= r["since_contact_coverage95"] <= 1.0
    # the EKF's online estimate follows the graph's on a short grasp
    assert g["trackers"]["ekf"]["ate_trans_mm"] == pytest.approx(g["trackers"]["graph"]["ate_trans_mm"], abs=0.05)
    assert set(res["goals"]) == {f"{k}_{goal}" for k in ("graph", "graph_lag", "ekf") for goal in
                                 ("cpu_p99_around_last<=2ms", "flat_end_vs_100_within_20%", "stale==0")}
    assert res["config"]["trackers"] == "graph,graph_lag,ekf"


def test_baseline_tree_timed_on_the_same_stream(tiny, tmp_path, capsys):
    """``--baseline-src`` this very tree: both sides run in children, the same code gives the
    same estimates, and the ratios are those of the two summaries."""
    bench = runpy.run_path(str(BENCH))
    out = tmp_path / "base.json"
    bench["main"](["--data", str(tiny), "--grasps", "tape_a_combined_00", "--far", "10",
                   "--trackers", "graph,ekf", "--baseline-src", str(BENCH.parents[1]), "--rounds", "1",
                   "--out", str(out)])
    capsys.readouterr()
    g = json.loads(out.read_text())["grasps"]["tape_a_combined_00"]
    assert set(g["baseline"]) == {"graph", "ekf"}
    for k, b in g["baseline"].items():
        new = g["trackers"][k]
        assert b["max_pose_diff"] == [0.0, 0.0, 0.0] and b["accepted"] == new["accepted"]
        assert b["ratio_median"] == pytest.approx(b["cpu_ms"]["median"] / new["cpu_ms"]["median"])
        assert b["ratio_p99"] == pytest.approx(b["cpu_ms"]["p99"] / new["cpu_ms"]["p99"])


def test_bad_input_is_one_line_and_writes_nothing(tiny, tmp_path, capsys):
    bench = runpy.run_path(str(BENCH))
    out = tmp_path / "real.json"
    for argv, says in ((["--data", str(tiny), "--trackers", "graph,bogus"], "--trackers: unknown ['bogus']"),
                       (["--data", str(tiny), "--grasps", "nope"], "--grasps:"),
                       (["--data", str(tmp_path / "absent")], "--data:"),
                       (["--data", str(tiny), "--baseline-src", str(tmp_path)], "--baseline-src:")):
        with pytest.raises(SystemExit) as exc:
            bench["main"]([*argv, "--out", str(out)])
        assert says in str(exc.value) + capsys.readouterr().err
        assert not out.exists()


def test_lockstep_times_both_trees_in_one_process(tiny, tmp_path, capsys):
    """``--lockstep`` with this very tree as BASE: BASE's trackers are other classes (its own
    import), advanced beside this tree's; the same code gives the same estimates and counters."""
    bench = runpy.run_path(str(BENCH))
    out = tmp_path / "lock.json"
    bench["main"](["--data", str(tiny), "--grasps", "tape_a_combined_00", "--far", "10",
                   "--trackers", "graph,ekf", "--baseline-src", str(BENCH.parents[1]), "--lockstep",
                   "--out", str(out)])
    capsys.readouterr()
    res = json.loads(out.read_text())
    g = res["grasps"]["tape_a_combined_00"]
    assert res["config"]["lockstep"] is True and "baseline_settings_dropped" not in g
    for k, b in g["baseline"].items():
        new = g["trackers"][k]
        assert b["max_pose_diff"] == [0.0, 0.0, 0.0] and b["accepted"] == new["accepted"]
        assert b["ratio_median"] == pytest.approx(b["cpu_ms"]["median"] / new["cpu_ms"]["median"])
    with pytest.raises(SystemExit) as exc:
        bench["main"](["--data", str(tiny), "--lockstep", "--out", str(out)])
    assert "--lockstep: needs --baseline-src" in str(exc.value) + capsys.readouterr().err


def test_import_beside_keeps_this_trees_modules():
    import sys

    from common.srctree import import_beside
    from fusion import types

    got = import_beside(BENCH.parents[1], "fusion", ("fusion.types",))["fusion.types"]
    assert got is not types and got.Measurement is not types.Measurement
    assert sys.modules["fusion.types"] is types
