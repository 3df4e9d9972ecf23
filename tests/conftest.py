"""Shared fixtures: seeded synthetic sequences and the real-data folder."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from eval.sequence import Sequence
from fusion.frames import pose_changes

REPO = Path(__file__).resolve().parents[1]


def real_data_dir() -> Path | None:
    """``$INHAND_REAL_DATA`` or ``../shared/data/real`` from the repo root, if it exists."""
    env = os.environ.get("INHAND_REAL_DATA")
    path = Path(env) if env else REPO.parent / "shared" / "data" / "real"
    return path if path.is_dir() else None


@pytest.fixture
def real_data() -> Path:
    path = real_data_dir()
    if path is None:
        pytest.skip("real data folder absent (set INHAND_REAL_DATA or provide ../shared/data/real)")
    return path


def make_sequence(name: str = "seq", length: int = 24, seed: int = 0) -> Sequence:
    """A small seeded synthetic sequence with every field filled."""
    rng = np.random.default_rng(seed)
    grippers = np.cumsum(rng.normal(scale=[0.3, 0.3, 0.01], size=(length, 3)), axis=0)
    return Sequence(
        name=name,
        stamps=np.arange(length) / 15.0,
        camera=rng.integers(0, 256, (length, 20, 30), dtype=np.uint8),
        tactile=rng.integers(0, 256, (length, 40, 30), dtype=np.uint8),
        gripper_poses=grippers,
        ground_truth=pose_changes(grippers),
        pregrasp_pose=np.array([100.0, 20.0, 0.1]),
        pregrasp_cov=np.diag([4.0, 4.0, 0.01]),
        meta={"object": "synthetic", "known": True, "motion": "combined", "source": "test"},
    )


@pytest.fixture
def sequence() -> Sequence:
    return make_sequence()


def simulate_combined(out: Path, objects: list[str], steps: int) -> Path:
    """One seeded (seed 0) combined-motion grasp of about ``steps`` steps per object, written to
    ``out``: the benches' smoke-test data."""
    from eval.sim.config import MotionConfig, SimConfig
    from eval.sim.generate import generate

    motion = MotionConfig(counts={"combined": 1}, train_counts={}, steps=steps)
    generate(SimConfig(preset="small", objects=objects, motion=motion), out, seed=0, workers=1)
    return out


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """The simulator's ``small`` preset (seed 0), made once per session (or ``$INHAND_SMALL_DATA``)."""
    env = os.environ.get("INHAND_SMALL_DATA")
    if env:
        return Path(env)
    from eval.sim.config import preset
    from eval.sim.generate import generate

    out = tmp_path_factory.mktemp("sim") / "small"
    generate(preset("small"), out, seed=0, workers=1)
    return out
