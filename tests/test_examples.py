"""The runnable examples in examples/ run end to end on tiny simulated data (as a user runs them).

Each runs as its own process from the repository root with this checkout first on the path, so
the example exercises this tree's code, not an installed copy.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_example(name: str, *args: str, timeout: float = 300) -> str:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
           "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / name), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{name} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_planner_loop_tracks_a_simulated_grasp():
    out = run_example("planner_loop.py", "--steps", "20")
    found = re.search(r"error ([0-9.]+) mm", out)
    assert found, out
    # tactile slip on a textured object: the final pose change is within 1 mm (0.08 mm measured)
    assert float(found.group(1)) < 1.0
    assert "step 20:" in out and "health flags" in out


def test_track_bag_round_trip_or_clean_skip(tmp_path):
    out = run_example("track_bag.py", "--out", str(tmp_path / "work"), "--steps", "12")
    if importlib.util.find_spec("rosbags") is None:
        assert out.startswith("skipped: needs the ros extra")
        return
    ates = [float(x) for x in re.findall(r"^sensors_g\d+: in-hand ATE ([0-9.]+) mm", out, re.MULTILINE)]
    assert len(ates) == 2 and all(a < 1.0 for a in ates), out
    for grasp in ("sensors_g000", "sensors_g001"):
        assert (tmp_path / "work" / "track" / "grasps" / grasp / "in_hand.tum").is_file()


@pytest.mark.slow
def test_small_training_trains_and_streams(tmp_path):
    out = run_example("small_training.py", "--out", str(tmp_path / "work"), "--epochs", "1")
    assert re.search(r"best validation: [0-9.]+ mm", out), out
    assert re.search(r"window \d+->\d+: change", out), out
    assert (tmp_path / "work" / "run" / "best.pt").is_file()
