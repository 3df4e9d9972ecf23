"""Value types validate their input; ground truth follows the paper's formula."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


def _numpy_reference_check(cov: np.ndarray, rtol: float = 1e-8) -> str | None:
    """The checks check_covariance made with numpy before its scalar path: None when accepted."""
    if not np.all(np.isfinite(cov)):
        return "finite"
    scale = max(float(np.max(np.abs(cov))), 1e-300)
    if not np.allclose(cov, cov.T, rtol=rtol, atol=rtol * scale):
        return "symmetric"
    try:
        np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        return "positive definite"
    return None


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**31), kind=st.sampled_from(["spd", "ill", "indef", "asym", "tiny_asym", "nan"]))
def test_scalar_covariance_check_agrees_with_numpys(seed, kind):
    from fusion.types import check_covariance

    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-6, 3, size=(3, 1))
    cov = a @ a.T
    if kind == "ill":
        w, v = np.linalg.eigh(cov)
        # condition up to 1e15; nearer the rounding limit (1e16-1e17) LAPACK and the scalar
        # path flip either way on about 1 % of matrices, rounding noise either way
        cov = (v * np.array([10.0 ** rng.uniform(-12, -8), 1.0, 1e3])) @ v.T
    elif kind == "indef":
        cov[2, 2] = -abs(cov[2, 2])
    elif kind == "asym":
        cov[0, 1] += 1e-3 * (abs(cov).max() + 1.0)
    elif kind == "tiny_asym":
        cov[0, 1] *= 1 + 1e-12
    elif kind == "nan":
        cov[1, 1] = np.nan
    expected = _numpy_reference_check(cov)
    if expected is None:
        out = check_covariance("C", cov)
        assert np.array_equal(out, 0.5 * (cov + cov.T))
    else:
        with pytest.raises(ValueError, match=expected):
            check_covariance("C", cov)


@settings(max_examples=300, deadline=None)
@given(theta=st.floats(-1e4, 1e4) | st.sampled_from([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0]))
def test_the_scalar_wrap_of_a_pose_is_se2s(theta):
    p = PoseEstimate(pose=np.array([0.0, 0.0, theta]), covariance=np.eye(3), stamp=0.0)
    assert p.pose[2] == float(se2.wrap_angle(theta))
