"""Every classical estimator on real ``gelsight_camera_slip`` grasps with default settings:
healthy on >= 90 % of the steps or saying why by name, never claiming less than its floor
(skips without data). Frames at 120x160: the recordings' 4:3 aspect, no finger boxes."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from estimators.runner import build_classical, run
from eval.pipelines.calibrate_classical import load_grasps

KINDS = ("optical_flow", "tactile_slip", "tactile_markers", "tactile_icp")
TWO = ("object002_065_40", "object002_065_50")  # stable, slip


@lru_cache(maxsize=2)
def _runs(root: str, names: tuple[str, ...]) -> dict:
    from pathlib import Path

    out = {}
    for name, seq in load_grasps(Path(root) / "gelsight_camera_slip", names).items():
        for kind in KINDS:
            est = build_classical(kind, seq.meta["sensor"])
            out[name, kind] = (est, run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)[1])
    return out


def _check(runs: dict) -> None:
    for (name, kind), (est, ms) in runs.items():
        assert len(ms) == 20
        std = np.sqrt([[m.covariance[0, 0], m.covariance[1, 1]] for m in ms])
        assert std.min() >= est.floor_mm * (1 - 1e-9), f"{name} {kind}: below the floor"
        assert all(m.extras["floor_mm"] == pytest.approx(est.floor_mm) for m in ms)
        healthy = np.array([m.extras["health_ok"] > 0 and not m.health for m in ms])
        if kind in ("optical_flow", "tactile_markers"):
            assert healthy.mean() >= 0.9, f"{name} {kind}: healthy on {healthy.mean():.0%}"
        # where it is not healthy it says why, by name (the box face is flat for the imprint)
        assert all(m.health for m, ok in zip(ms, healthy) if not ok), f"{name} {kind}: silent"


@pytest.mark.real
def test_two_real_grasps_healthy_or_flagged_and_above_the_floor(real_data):
    _check(_runs(str(real_data), TWO))
    for name in TWO:
        _, ms = _runs(str(real_data), TWO)[name, "tactile_slip"]
        assert {f for m in ms for f in m.health} <= {"flat_surface", "contact_lost", "lost"}


@pytest.mark.real
@pytest.mark.slow
def test_all_real_grasps(real_data):
    names = tuple(sorted(p.name for p in (real_data / "gelsight_camera_slip").iterdir() if p.is_dir()))
    _check(_runs(str(real_data), names))
