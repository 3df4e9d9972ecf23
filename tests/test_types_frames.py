"""Value types validate their input; ground truth follows the paper's formula."""

from __future__ import annotations

import numpy as np
import pytest

from fusion import se2
from fusion.frames import absolute_poses, in_hand_poses, pose_changes, world_poses
from fusion.types import Measurement, PoseEstimate


def _m(**kw):
    args = dict(mean=[1.0, 2.0, 0.1], covariance=np.eye(3), i0=0, i1=1, t0=0.0, t1=0.1, source="x")
    args.update(kw)
    return Measurement(**args)


def test_measurement_is_frozen_and_read_only():
    m = _m()
    with pytest.raises(AttributeError):
        m.i0 = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        m.mean[0] = 5.0


@pytest.mark.parametrize("kw, match", [
    (dict(mean=[np.nan, 0, 0]), "finite"),
    (dict(mean=[1, 2]), "shape"),
    (dict(covariance=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "symmetric"),
    (dict(covariance=np.diag([1.0, -1.0, 1.0])), "positive definite"),
    (dict(covariance=np.full((3, 3), np.inf)), "finite"),
    (dict(i0=2, i1=2), "span"),
    (dict(t0=1.0, t1=0.5), "stamps"),
    (dict(source=""), "source"),
])
def test_measurement_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        _m(**kw)


def test_pose_estimate_wraps_angle_and_validates():
    p = PoseEstimate(pose=[0, 0, 3 * np.pi], covariance=np.eye(3), stamp=1.0)
    assert p.pose[2] == pytest.approx(np.pi)
    with pytest.raises(ValueError, match="positive definite"):
        PoseEstimate(pose=[0, 0, 0], covariance=np.zeros((3, 3)), stamp=0.0)


def test_pose_changes_hand_computed():
    # the gripper moves +3 mm along its own x while facing robot +y: the fixed object appears
    # at -3 mm along the hand's x.
    g = np.array([[10.0, 5.0, np.pi / 2], [10.0, 8.0, np.pi / 2]])
    assert np.allclose(pose_changes(g), [[0, 0, 0], [-3, 0, 0]], atol=1e-12)
    # applied to the poses as recorded, the formula expresses the change along robot axes
    assert np.allclose(pose_changes(g, hand_frame=False), [[0, 0, 0], [0, -3, 0]], atol=1e-12)
    # a gripper turning by +0.2 rad about its own origin turns the object by -0.2 rad
    g = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.2]])
    assert np.allclose(pose_changes(g), [[0, 0, 0], [0, 0, -0.2]])


def test_pose_changes_object_mode_and_identity_start():
    o = np.array([[1.0, 1.0, 0.0], [2.0, 1.0, 0.0], [2.0, 1.0, np.pi / 2]])
    assert np.allclose(pose_changes(o, moving="object"), [[0, 0, 0], [1, 0, 0], [1, 0, np.pi / 2]])


def test_pose_changes_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        pose_changes(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        pose_changes(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="moving"):
        pose_changes(np.zeros((2, 3)), moving="table")  # type: ignore[arg-type]


def test_world_pose_of_fixed_object_is_constant():
    rng = np.random.default_rng(3)
    grippers = rng.normal(size=(6, 3)) * [20, 20, 0.3]
    pregrasp = np.array([300.0, -40.0, 0.7])
    d = pose_changes(grippers)
    assert np.allclose(world_poses(d, gripper0=grippers[0], pregrasp=pregrasp, grippers=grippers),
                       pregrasp, atol=1e-9)
    q = in_hand_poses(d, gripper0=grippers[0], pregrasp=pregrasp)
    assert np.allclose(q, se2.between(grippers, pregrasp[None]), atol=1e-9)


def test_absolute_poses_matches_world_poses_when_object_frame_is_hand_frame():
    d = np.array([[0.0, 0.0, 0.0], [2.0, -1.0, 0.3]])
    g0 = np.array([50.0, 10.0, 0.4])
    assert np.allclose(absolute_poses(g0, d), world_poses(d, gripper0=g0, pregrasp=g0))
