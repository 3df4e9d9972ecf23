"""Static occluders (fingers seen from a camera on the gripper) are found and masked by the
optical-flow estimator without hand-entered boxes; ``finger_rects`` stays an override."""

from __future__ import annotations

import cv2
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
    # cells around the bar's corners are masked, hardly any on the object's side (a corner
    # within an LK window of the bar's edge tracks as static: measured 65 of 3200 px, seed 0);
    # the motion is kept (measured: 0.03 / 0.67 mm of 2.9 / 3.7 mm)
    assert est.static_mask[:, :72].any() and est.static_mask[:, 80:].mean() < 0.05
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


def _few_object_corners(n=16, *, seed=0, dots=2, step_px=0.8):
    """A static textured finger band above and below (most of the corners) and a plain object
    with ``dots`` dark squares (4 corners each, fewer than ``min_inliers`` for one square)
    sliding ``step_px`` per frame along the image u axis. Returns (truth (2,) hand mm, frames)."""
    rng = np.random.default_rng(seed)
    band = cv2.GaussianBlur(rng.uniform(0, 255, (80, 120)), (0, 0), 1.5)
    band = 190 + 2.5 * (band - band.mean())
    pattern = np.full((80, 120), 150.0)
    for u, v in rng.uniform([50, 30], [70, 50], (dots, 2)).astype(int):
        cv2.rectangle(pattern, (u - 2, v - 2), (u + 2, v + 2), 20.0, -1)
    box = np.pad(np.ones((36, 36)), ((22, 22), (40, 44)))
    frames = []
    for k in range(n):
        warp = np.float32([[1, 0, step_px * k], [0, 1, 0]])
        img = np.where(cv2.warpAffine(box, warp, (120, 80)) > 0.5,
                       cv2.warpAffine(pattern, warp, (120, 80), borderValue=150.0), 60.0)
        img[:20], img[60:] = band[:20], band[60:]
        frames.append(np.clip(img + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8))
    lin = np.asarray(CAMERA["hand_from_image"])[:, :2]
    return lin @ np.array([step_px * (n - 1), 0.0]), np.stack(frames)


@pytest.mark.parametrize("dots,seed", ((1, 0), (2, 0), (2, 1)))
def test_a_static_majority_does_not_win_the_fit(dots, seed):
    """About 100 static corners on the fingers against 4-8 on the object: the two-motion
    model masks the fingers and the object's motion is recovered (measured error 0.29 / 0.26 /
    0.26 mm of 3.6 mm; the one-motion rule that needed ``min_inliers`` moving features: 3.10 /
    1.36 / 2.65 mm)."""
    truth, frames = _few_object_corners(dots=dots, seed=seed)
    est = OpticalFlowEstimator(camera=CAMERA)
    poses, _ = run(est, stamps=np.arange(len(frames)) / 15.0, camera=frames)
    assert np.abs(poses[-1, :2] - truth).sum() < 0.15 * np.abs(truth).sum()
    assert est.static_mask[:20].any() and est.static_mask[60:].any()
