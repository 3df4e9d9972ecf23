"""Smoke test of bench/pipeline_speed.py on a tiny simulated dataset: every case, the pipelines,
every component, the same fused result, JSON written atomically."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

BENCH = Path(__file__).resolve().parents[1] / "bench" / "pipeline_speed.py"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """Two objects (textured tape, flat box), one combined grasp of ~8 steps each."""
    from tests.conftest import simulate_combined

    return simulate_combined(tmp_path_factory.mktemp("sim") / "tiny", ["tape_a", "box_a"], 8)


def test_one_grasp_in_process_the_pipelines_agree(tiny):
    import cv2
    import torch

    bench = runpy.run_path(str(BENCH))
    threads = torch.get_num_threads(), cv2.getNumThreads()
    try:
        runs = {p: bench["summarise"](bench["run_grasp"](
            {"data": str(tiny), "name": "tape_a_combined_00", "steps": 4, "preset": "shipped",
             "pipeline": p})) for p in ("baseline", "new_icp", "new", "new_seq")}
    finally:
        torch.set_num_threads(threads[0])
        cv2.setNumThreads(threads[1])
    # threads + onnxruntime change no result; the direct tactile path changes it only slightly
    assert runs["baseline"]["final_pose"] == pytest.approx(runs["new_icp"]["final_pose"], abs=1e-3)
    assert runs["baseline"]["final_pose"] == pytest.approx(runs["new"]["final_pose"], abs=0.1)
    cmp = bench["compare"](runs)
    assert cmp["same_final_pose"] and cmp["ratio_tactile"]["tactile_icp_cpu_median"] > 0
    # the factory default (sequential) gives what the threads give
    assert cmp["same_final_pose_seq"] and cmp["ratio_seq"]["total_cpu_median"] > 0
    goals = bench["goals"]({"shipped/short/textured": {"grasp": "tape_a_combined_00", **runs, **cmp}})
    assert all("(new_seq)" in g for g in goals) and len(goals) == 3
    acc = runs["new_seq"]["accuracy"]  # the simulated grasp has ground truth
    assert acc["acc_trans_mm"] >= 0 and acc["acc_rot_deg"] >= 0
    for run in runs.values():
        assert run["steps"] == 4 and run["counters"]["estimator_errors"] == 0
        comp = run["components"]
        assert set(comp) == {"dgml", "optical_flow", "tactile_slip", "tactile_icp", "tracker"}
        parts = sum(c["cpu_ms"]["median"] for c in comp.values())
        assert 0 < parts and run["total"]["cpu_ms"]["max"] > 0
    assert bench["ratios"](runs["baseline"], runs["new"])["total_cpu_median"] > 0


def test_rounds_are_pooled_with_each_runs_median_and_the_code_change_ratio(tiny):
    """``pooled`` keeps each run's median step; ``compare`` gives base_seq / new_seq in total and
    per round of the alternation (here the same run twice each: every ratio 1)."""
    import cv2
    import torch

    bench = runpy.run_path(str(BENCH))
    threads = torch.get_num_threads(), cv2.getNumThreads()
    try:
        raw = bench["run_grasp"]({"data": str(tiny), "name": "box_a_combined_00", "steps": 3,
                                  "preset": "shipped", "pipeline": "new_seq"})
    finally:
        torch.set_num_threads(threads[0])
        cv2.setNumThreads(threads[1])
    runs = {p: bench["pooled"]([raw, raw]) for p in ("new_seq", "base_seq")}
    want = 1e3 * float(np.median(raw["cpu"]))
    assert runs["new_seq"]["round_cpu_median_ms"] == pytest.approx([want, want])
    cmp = bench["compare"](runs)
    assert cmp["round_ratio_base_seq"] == pytest.approx([1.0, 1.0])
    assert cmp["ratio_base_seq"]["total_cpu_median"] == pytest.approx(1.0)


@pytest.mark.slow
def test_pipeline_bench_reports_components_and_ratios(tiny, tmp_path, capsys):
    bench = runpy.run_path(str(BENCH))
    out = tmp_path / "speed.json"
    bench["main"](["--data", str(tiny), "--long-data", str(tiny), "--presets", "shipped",
                   "--short-steps", "3", "--long-steps", "5", "--out", str(out)])
    res = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == res
    assert set(res["cases"]) == {f"shipped/{n}/{k}" for n in ("short", "long")
                                 for k in ("textured", "flat")}
    for key, case in res["cases"].items():
        assert case["grasp"].startswith("tape_a" if key.endswith("textured") else "box_a")
        assert case["same_final_pose"]  # parallel + onnxruntime change no result
        assert case["ratio_tactile"]["total_cpu_median"] > 0
        assert case["same_final_pose_seq"]  # threads change no result
        for p in ("baseline", "new_icp", "new", "new_seq"):
            run = case[p]
            assert run["steps"] == (3 if "/short/" in key else 5)
            assert set(run["components"]) == {"dgml", "optical_flow", "tactile_slip",
                                              "tactile_icp", "tracker"}
            t = run["total"]["cpu_ms"]
            assert 0 < t["median"] <= t["p90"] <= t["p99"] <= t["max"]
            assert run["minflt_per_step"] >= 0
        assert case["ratio"]["total_cpu_median"] > 0
    assert any("cpu median <= 8.0 ms" in g for g in res["goals"])
    assert res["config"]["load_average_before"]


@pytest.mark.slow
def test_rounds_pool_alternating_runs(tiny, capsys):
    bench = runpy.run_path(str(BENCH))
    bench["main"](["--data", str(tiny), "--presets", "shipped", "--short-steps", "3",
                   "--rounds", "2", "--textured", "tape_a", "--flat", "box_a",
                   "--pipelines", "baseline,new"])
    res = json.loads(capsys.readouterr().out)
    for case in res["cases"].values():
        assert "new_icp" not in case and "ratio_tactile" not in case
        for p in ("baseline", "new"):
            assert case[p]["rounds"] == 2 and case[p]["steps"] == 3
            assert case[p]["total"]["cpu_ms"]["max"] > 0


def test_a_run_without_data_is_one_line_and_an_exit(capsys):
    bench = runpy.run_path(str(BENCH))
    with pytest.raises(SystemExit, match="--data DATA is required"):
        bench["main"](["--presets", "shipped"])


def test_baseline_src_goes_first_on_the_child_import_path(monkeypatch, tmp_path):
    """``--baseline-src``: the baseline's child imports the packages of that tree."""
    import subprocess

    bench = runpy.run_path(str(BENCH))
    seen = {}

    class Done:
        returncode, stdout, stderr = 0, '{"ok": 1}\n', ""

    def fake_run(cmd, env=None, **kw):
        if env is not None:  # the worker; git rev-parse (``common.srctree.describe``) has no env
            seen["path"] = env["PYTHONPATH"].split(__import__("os").pathsep)
        Done.returncode = 0 if env is not None else 128
        return Done()

    monkeypatch.setattr(subprocess, "run", fake_run)
    assert bench["in_child"]({"pipeline": "baseline"}, src=tmp_path) == {"ok": 1}
    assert seen["path"][0] == str(tmp_path)
    bench["in_child"]({"pipeline": "new_seq"})
    assert str(tmp_path) not in seen["path"]
    from common.srctree import describe

    assert describe(None) is None and describe(tmp_path) == str(tmp_path)
    with pytest.raises(SystemExit):
        bench["parse"](["--pipelines", "new_seq"])  # the baseline is always run
    with pytest.raises(SystemExit):
        bench["parse"](["--pipelines", "baseline,base_seq"])  # base_seq needs --baseline-src
    same = {"poses": [[0, 0, 0], [1.0, 2.0, 0.1]]}
    moved = {"poses": [[0, 0, 0], [1.0, 2.002, 0.1]]}
    out = bench["trajectories"]({"new_seq": [same], "base_seq": [same]})
    assert out["same_trajectory"] and out["max_pose_diff_base_seq"] == [0, 0, 0]
    out = bench["trajectories"]({"new_seq": [same, moved], "base_seq": [same, same]})
    assert not out["same_trajectory"] and out["max_pose_diff_base_seq"][1] == pytest.approx(0.002)
