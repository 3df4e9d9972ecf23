"""Static occluders (fingers seen from a camera on the gripper) are found and masked by the
optical-flow estimator without hand-entered boxes; ``finger_rects`` stays an override."""

from __future__ import annotations

import numpy as np
import pytest

import estimators_synth as S
from estimators.flow import OpticalFlowConfig, OpticalFlowEstimator
from estimators.runner import run

CAMERA = dict(S.CAMERA, finger_rects=[])


def _frames(n=20, seed=0):
    """The textured object moves over most of the view (cloth around it); a textured bar over the left 60 % of the
    image stays put (a finger with screws and edges)."""
    gt = S.trajectory(n, trans_mm=4.0, rot_deg=6.0, seed=seed)
    frames = S.camera_frames(gt, seed=seed, half_size_mm=(9.0, 12.0))
    bar = S.render(CAMERA["hand_from_image"], (80, 120), np.zeros(3), S.texture(seed=seed + 7, blur=8.0),
                   tex_mm_per_px=0.08, gain=40.0, base=110.0)
    frames[:, :, :72] = bar[:, :72]
    rng = np.random.default_rng(seed)
    noisy = frames.astype(int) + rng.integers(-1, 2, frames.shape)  # a grey level of sensor noise
    return gt, np.clip(noisy, 0, 255).astype(np.uint8)


def _error(camera, frames, gt, **cfg):
    est = OpticalFlowEstimator(camera=camera, config=OpticalFlowConfig(**cfg))
    poses, _ = run(est, stamps=np.arange(len(frames)) / 15.0, camera=frames)
    return float(np.abs(poses[-1, :2] - gt[-1, :2]).sum()), est


@pytest.mark.parametrize("seed", (0, 1))
def test_static_bar_is_masked_automatically(seed):
    gt, frames = _frames(seed=seed)
    auto, est = _error(CAMERA, frames, gt)
    # cells around the bar's corners are masked, none on the object's side; the motion is kept
    # (measured: 0.23 / 0.76 mm of 2.9 / 3.7 mm; RANSAC alone gets 0.23 / 0.43 mm here, the
    # mask matters where the static features outnumber the moving ones, see docs/estimators.md)
    assert est.static_mask[:, :72].any() and not est.static_mask[:, 80:].any()
    assert auto < 0.25 * np.abs(gt[-1, :2]).sum()


def test_finger_rects_override_the_automatic_mask():
    gt, frames = _frames()
    rects, est = _error(dict(CAMERA, finger_rects=[[0, 0, 72, 80]]), frames, gt)
    assert not est.static_mask.any() and not est.auto_occluders
    assert rects < 0.3 * np.abs(gt[-1, :2]).sum()


def test_a_still_scene_masks_nothing():
    frames = np.repeat(_frames()[1][:1], 6, axis=0)
    frames = np.clip(frames.astype(int) + np.random.default_rng(3).integers(-1, 2, frames.shape), 0, 255)
    _, est = _error(CAMERA, frames.astype(np.uint8), np.zeros((6, 3)))
    assert not est.static_mask.any()
