"""SIGKILL at seeded random moments of simulate / import-folder / eval / track: the output is
either the previous state (byte-identical) or a complete, valid result, and the rerun works.

Each command first runs to completion once (its duration sets the range of kill moments and
its output is the "previous state"); then it is started again with different settings and
killed 5 times at ``rng.uniform(0.05, 1.0) * duration`` (seed 0). Slow: real subprocesses.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from eval.validate import validate_dataset

from tests.faults.util import REPO, cli, dataset, snapshot

pytestmark = pytest.mark.slow
MOMENTS = 5


def _timed(args) -> float:
    t0 = time.perf_counter()
    proc = cli(*args, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return time.perf_counter() - t0


def _kill_at(args, delay: float) -> int | None:
    """Start ``inhand ARGS``, SIGKILL it after ``delay`` s; its exit code if it ended first."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "eval.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=delay)
        return proc.returncode
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        return None


def _moments(duration: float, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.05, 1.0, MOMENTS) * duration


def _no_half_result(out, before, complete) -> str:
    """'previous' or 'complete'; fails on anything in between."""
    now = snapshot(out)
    if now == before:
        return "previous"
    assert complete(out), f"{out}: neither the previous state nor a complete result"
    return "complete"


def _run_kills(args, rerun_args, out, before, complete, duration, seed, refuses_existing=False):
    seen = []
    for delay in _moments(duration, seed):
        _kill_at(args, float(delay))
        state = _no_half_result(out, before, complete)
        seen.append(state)
        if state == "complete":
            before = snapshot(out)  # a finished run is the new previous state
    if refuses_existing and "complete" in seen:
        # a kill came after the run had finished (a loaded machine): a command that never
        # overwrites a dataset must refuse the rerun and leave the finished one as it was
        assert cli(*rerun_args, timeout=900).returncode == 1
        assert snapshot(out) == before
    else:
        assert cli(*rerun_args, timeout=900).returncode == 0  # the rerun succeeds
    assert complete(out)
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".tmp-")]
    return seen


def _valid(n: int):
    return lambda out: (out / "manifest.json").is_file() and validate_dataset(out) == [] \
        and len(json.loads((out / "manifest.json").read_text())["sequences"]) >= n


def test_simulate_killed(tmp_path):
    out = tmp_path / "o" / "sim"
    args = ["simulate", "--preset", "small", "--out", str(out)]
    duration = _timed(args)
    n = len(json.loads((out / "manifest.json").read_text())["sequences"])
    import shutil

    shutil.rmtree(out)  # the previous state is "no dataset"
    _run_kills(args, args, out, {}, _valid(n), duration, seed=0, refuses_existing=True)


def _frames(folder, n=8, seed=0):
    import cv2

    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        cv2.imwrite(str(folder / f"cam_{i:04d}.png"), rng.integers(0, 256, (96, 128), dtype=np.uint8))


def test_import_folder_killed(tmp_path):
    out = tmp_path / "o" / "ds"
    args = ["import-folder", str(tmp_path / "src"), str(out), "--camera-prefix", "cam_", "--overwrite"]
    _frames(tmp_path / "src" / "g1")
    _timed(args)
    for k in range(2, 6):
        _frames(tmp_path / "src" / f"g{k}", seed=k)
    duration = _timed(args)
    import shutil

    shutil.rmtree(out)
    _frames_args = ["import-folder", str(tmp_path / "src" / "g1"), str(out), "--camera-prefix", "cam_"]
    assert cli(*_frames_args).returncode == 0  # previous state: one grasp
    before = snapshot(out)
    _run_kills(args, args, out, before, _valid(5), duration, seed=1)


def _consistent_results(out) -> bool:
    try:
        cfg = json.loads((out / "config.json").read_text())
        metrics = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    if "meta" in metrics:  # eval: the metrics were made with this config
        return metrics["meta"]["seed"] == cfg["seed"] and (out / "report.md").is_file()
    return set(metrics["grasps"]) == {"a", "b"} and cfg["tracker"] == "ekf"


def test_eval_killed(tmp_path):
    ds = dataset(tmp_path / "ds")
    out = tmp_path / "o" / "res"
    _timed(["eval", "--data", str(ds.root), "--out", str(out), "--seed", "0"])
    before = snapshot(out)
    args = ["eval", "--data", str(ds.root), "--out", str(out), "--seed", "1"]
    duration = _timed(["eval", "--data", str(ds.root), "--out", str(tmp_path / "o2"), "--seed", "1"])
    seen = _run_kills(args, args, out, before, _consistent_results, duration, seed=2)
    assert json.loads((out / "config.json").read_text())["seed"] == 1, seen


def test_track_killed(tmp_path):
    ds = dataset(tmp_path / "ds")
    out = tmp_path / "o" / "run"
    base = ["track", "--data", str(ds.root), "--out", str(out), "--estimators", "tactile_slip",
            "--bag-format", "none"]
    _timed([*base, "--tracker", "graph"])
    before = snapshot(out)
    args = [*base, "--tracker", "ekf"]
    duration = _timed([*args[:4], str(tmp_path / "o2"), *args[5:]])
    _run_kills(args, args, out, before, _consistent_results, duration, seed=3)
