"""The same scene at two resolutions: the classical estimators stay healthy and accurate, and
their floors follow the pixel size in mm (scale-aware thresholds, no raw-pixel counts)."""

from __future__ import annotations

import numpy as np
import pytest

import estimators_synth as S
from estimators.flow import OpticalFlowEstimator
from estimators.runner import run
from estimators.tactile_slip import TactileSlipEstimator


def _camera(k: int) -> dict:
    """``S.CAMERA`` at k times the resolution (same field of view in mm)."""
    a = np.asarray(S.CAMERA["hand_from_image"], float)
    lin = a[:, :2] / k
    off = a[:, 2] + a[:, :2] @ np.full(2, -0.5 + 0.5 / k)  # pixel centres of the finer grid
    return dict(S.CAMERA, height=80 * k, width=120 * k, finger_rects=[],
                hand_from_image=np.column_stack([lin, off]).tolist())


def _tactile(k: int) -> dict:
    a = np.asarray(S.TACTILE["hand_from_image"], float)
    off = a[:, 2] + a[:, :2] @ np.full(2, -0.5 + 0.5 / k)
    return dict(S.TACTILE, height=160 * k, width=120 * k, mm_per_px=0.1 / k,
                hand_from_image=np.column_stack([a[:, :2] / k, off]).tolist())


@pytest.mark.parametrize("kind", ("optical_flow", "tactile_slip"))
def test_two_resolutions_same_verdict(kind):
    gt = S.trajectory(12, trans_mm=2.0, rot_deg=5.0, seed=4)
    rng = np.random.default_rng(0)
    out = {}
    for k in (1, 2):
        if kind == "optical_flow":
            sensor, tex, shape, mmpx = _camera(k), S.texture(seed=0, blur=8.0), (80 * k, 120 * k), 0.08
            est = OpticalFlowEstimator(camera=sensor)
            half = (8.0, 6.0)
        else:
            sensor, tex, shape, mmpx = _tactile(k), S.texture(seed=1, blur=4.0), (160 * k, 120 * k), 0.05
            est = TactileSlipEstimator(tactile=sensor)
            half = None
        frames = np.stack([S.render(sensor["hand_from_image"], shape, p, tex, tex_mm_per_px=mmpx,
                                    half_size_mm=half, base=140.0) for p in gt])
        frames = np.clip(frames.astype(int) + rng.integers(-1, 2, frames.shape), 0, 255).astype(np.uint8)
        key = "camera" if kind == "optical_flow" else "tactile"
        poses, ms = run(est, stamps=np.arange(len(gt)) / 15.0, **{key: frames})
        out[k] = (float(np.abs(poses[-1, :2] - gt[-1, :2]).sum()),
                  float(np.mean([m.extras["health_ok"] > 0 and not m.health for m in ms])), est.floor_mm)
    (e1, h1, f1), (e2, h2, f2) = out[1], out[2]
    assert h1 == h2 == 1.0
    assert e1 < 0.15 * np.abs(gt[-1, :2]).sum() and e2 < 0.15 * np.abs(gt[-1, :2]).sum()
    assert f2 == pytest.approx(f1 / 2)
