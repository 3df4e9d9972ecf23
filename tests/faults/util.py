"""Shared helpers of the fault-injection suite: tiny datasets, snapshots, the CLI in a child."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from eval.sequence import Sequence
from eval.store import Dataset
from fusion.frames import pose_changes

REPO = Path(__file__).resolve().parents[2]


def tiny(name: str = "g", length: int = 12, seed: int = 0) -> Sequence:
    """A seeded grasp with sensor metadata that matches its frames."""
    from eval.importers.folder import FolderOptions, sensor_meta

    rng = np.random.default_rng(seed)
    grippers = np.cumsum(rng.normal(scale=[0.3, 0.3, 0.01], size=(length, 3)), axis=0)
    opts = FolderOptions(camera_size=(20, 30), tactile_size=(24, 32))
    return Sequence(name=name, stamps=np.arange(length) / 15.0,
                    camera=rng.integers(0, 256, (length, 20, 30), dtype=np.uint8),
                    tactile=rng.integers(0, 256, (length, 24, 32), dtype=np.uint8),
                    gripper_poses=grippers, ground_truth=pose_changes(grippers),
                    pregrasp_pose=np.array([100.0, 20.0, 0.1]), pregrasp_cov=np.diag([4.0, 4.0, 0.01]),
                    meta={"object": "synthetic", "source": "test",
                          "sensor": sensor_meta(opts, (20, 30), (24, 32))})


def dataset(root: Path, names=("a", "b")) -> Dataset:
    ds = Dataset.create(root)
    for i, n in enumerate(names):
        ds.add(tiny(n, seed=i))
    ds.set_splits({"eval": list(names)})
    return ds


def snapshot(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under ``root`` (empty when absent)."""
    root = Path(root)
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def edit_manifest(root: Path, fn) -> None:
    path = Path(root) / "manifest.json"
    m = json.loads(path.read_text())
    fn(m)
    path.write_text(json.dumps(m))


def cli(*args: str, env: dict | None = None, preexec=None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m eval.cli ARGS`` in a child process from the repository root."""
    full = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run([sys.executable, "-m", "eval.cli", *args], cwd=REPO, env=full,
                          capture_output=True, text=True, timeout=timeout, preexec_fn=preexec)


def one_error(stderr: str) -> str:
    """The one ``inhand: error:`` line of ``stderr`` (progress bars aside); fails on tracebacks."""
    assert "Traceback" not in stderr, stderr[-2000:]
    lines = [ln for ln in stderr.splitlines() if ln.startswith("inhand: error:")]
    assert len(lines) == 1, stderr[-2000:]
    return lines[0]
