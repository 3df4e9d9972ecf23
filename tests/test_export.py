"""Trajectory export: TUM (checked against evo), CSV with covariances, pose bags (ROS 1 / ROS 2)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from eval.export import (COV_COLUMNS, ExportError, PoseTrack, csv_text, quaternion_from_yaw,
                         read_tum, ros_covariance, tum_text, write_csv, write_pose_bag, write_tum)
from eval.metrics import ate
from fusion import se2

finite = st.floats(-5e3, 5e3, allow_nan=False)


def _track(n: int = 25, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.cumsum(rng.normal(scale=[2.0, 2.0, 0.05], size=(n, 3)), axis=0)
    poses[:, 2] = se2.wrap_angle(poses[:, 2])
    a = rng.normal(size=(n, 3, 3)) * np.array([1.0, 1.0, 0.01])
    covs = a @ np.swapaxes(a, 1, 2) + np.diag([0.1, 0.1, 1e-5])
    return 100.0 + np.arange(n) / 15.0, poses, covs


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (6, 3), elements=finite))
def test_tum_round_trip(poses):
    poses[:, 2] = se2.wrap_angle(poses[:, 2] / 1e3)
    stamps = np.arange(6) * 0.1
    text = tum_text(stamps, poses)
    rows = np.array([[float(v) for v in line.split()] for line in text.splitlines()])
    assert rows.shape == (6, 8)
    np.testing.assert_allclose(rows[:, 1:3], poses[:, :2] * 1e-3, rtol=1e-8, atol=1e-12)  # metres
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)
    back = np.arctan2(rows[:, 6], rows[:, 7]) * 2.0
    np.testing.assert_allclose(se2.wrap_angle(back - poses[:, 2]), 0.0, atol=1e-7)


def test_write_and_read_tum(tmp_path):
    stamps, poses, _ = _track()
    path = write_tum(tmp_path / "sub" / "est.tum", stamps, poses)
    s, p = read_tum(path)
    np.testing.assert_allclose(s, stamps, atol=1e-9)
    np.testing.assert_allclose(p[:, :2], poses[:, :2], atol=1e-5)
    np.testing.assert_allclose(se2.wrap_angle(p[:, 2] - poses[:, 2]), 0, atol=1e-7)
    np.testing.assert_allclose(quaternion_from_yaw(np.array([np.pi]))[0], [0, 0, 1, 0], atol=1e-12)
    (tmp_path / "bad.tum").write_text("1 2 3\n")
    with pytest.raises(ExportError, match="bad.tum: expected 8 columns"):
        read_tum(tmp_path / "bad.tum")


def test_tum_matches_our_ate_in_evo(tmp_path):
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.tools import file_interface

    stamps, ref, _ = _track(seed=1)
    est = se2.compose(ref, np.random.default_rng(2).normal(scale=[1.5, 1.0, 0.02], size=ref.shape))
    ref_t = file_interface.read_tum_trajectory_file(str(write_tum(tmp_path / "ref.tum", stamps, ref)))
    est_t = file_interface.read_tum_trajectory_file(str(write_tum(tmp_path / "est.tum", stamps, est)))
    ours = ate(est, ref)
    for relation, value, scale in ((evo_metrics.PoseRelation.translation_part, ours.trans_rmse, 1e3),
                                   (evo_metrics.PoseRelation.rotation_angle_deg, ours.rot_rmse, 1.0)):
        metric = evo_metrics.APE(relation)
        metric.process_data((ref_t, est_t))
        got = metric.get_statistic(evo_metrics.StatisticsType.rmse) * scale
        assert got == pytest.approx(value, rel=1e-6)
    assert ours.trans_rmse > 0.5  # the perturbation is measurable, not a trivial zero


def test_csv_with_covariances_and_extras(tmp_path):
    stamps, poses, covs = _track(n=4)
    text = csv_text(stamps, poses, covs, extras={"alpha": np.array([0.1, 0.2, 0.3, 0.4])})
    header, *rows = text.strip().splitlines()
    assert header.split(",") == ["stamp_s", "x_mm", "y_mm", "theta_rad", *COV_COLUMNS, "alpha"]
    vals = np.array([[float(v) for v in r.split(",")] for r in rows])
    np.testing.assert_allclose(vals[:, 1:4], poses, rtol=1e-8)
    np.testing.assert_allclose(vals[:, 5], covs[:, 0, 1], rtol=1e-8)  # cov_xy
    np.testing.assert_allclose(vals[:, 9], covs[:, 2, 2], rtol=1e-8)  # var_theta
    np.testing.assert_allclose(vals[:, -1], [0.1, 0.2, 0.3, 0.4])
    with pytest.raises(ExportError, match="extra column 'alpha' has shape"):
        csv_text(stamps, poses, covs, extras={"alpha": np.zeros(3)})
    with pytest.raises(ExportError, match=r"covariances \(T, 3, 3\)"):
        write_csv(tmp_path / "x.csv", stamps, poses, covs[:, :2])
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_ros_covariance_units():
    cov = np.array([[4.0, 1.0, 0.02], [1.0, 9.0, -0.03], [0.02, -0.03, 0.01]])
    out = ros_covariance(cov).reshape(6, 6)
    np.testing.assert_allclose(out[:2, :2], cov[:2, :2] * 1e-6)  # mm^2 -> m^2
    np.testing.assert_allclose([out[0, 5], out[5, 1]], [0.02e-3, -0.03e-3])  # mm rad -> m rad
    assert out[5, 5] == 0.01 and out[2, 2] == out[3, 3] == out[4, 4] == 1e-9
    np.testing.assert_allclose(out, out.T)
    assert np.all(np.linalg.eigvalsh(out) > 0)


def test_ros_covariance_rotates_into_the_parent_frame_as_the_tracker_api():
    api = pytest.importorskip("fusion.api")
    from fusion.types import PoseEstimate

    from eval.export import planar_covariance

    cov = np.array([[9.0, 2.0, 0.05], [2.0, 1.0, -0.02], [0.05, -0.02, 0.004]])
    pose = np.array([10.0, -4.0, 0.9])
    est = PoseEstimate(pose, cov, 0.0)
    state = api.TrackState(index=0, stamp=0.0, change=est, in_hand=est, world=est)
    theirs = np.array(state.to_ros_pose_with_covariance(frame="world")["covariance"]).reshape(6, 6)
    ours = ros_covariance(cov, pose[2]).reshape(6, 6)
    planar = [0, 1, 5]
    np.testing.assert_allclose(ours[np.ix_(planar, planar)], theirs[np.ix_(planar, planar)], rtol=1e-12)
    # a long thin ellipse along the object's x axis points along the yaw in the parent frame
    thin = ros_covariance(np.diag([100.0, 1e-4, 1e-6]), np.pi / 2).reshape(6, 6)
    assert thin[1, 1] == pytest.approx(100e-6) and thin[0, 0] < 1e-9
    np.testing.assert_allclose(planar_covariance(ros_covariance(cov, pose[2]), pose[2]), cov, rtol=1e-12)


@pytest.mark.parametrize("ros,storage", [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")])
def test_pose_bag_round_trip(tmp_path, ros, storage):
    pytest.importorskip("rosbags")
    from rosbags.highlevel import AnyReader

    stamps, poses, covs = _track(n=10)
    path = tmp_path / ("poses.bag" if ros == 1 else "poses")
    write_pose_bag(path, {"/inhand/in_hand": PoseTrack(stamps, poses, covs, "gripper"),
                          "/inhand/world": PoseTrack(stamps, poses + 5, None, "world")},
                   ros=ros, storage=storage)
    got: dict[str, list] = {}
    with AnyReader([path]) as reader:
        assert {c.msgtype for c in reader.connections} == {"geometry_msgs/msg/PoseWithCovarianceStamped"}
        for conn, t_ns, raw in reader.messages():
            got.setdefault(conn.topic, []).append((t_ns, reader.deserialize(raw, conn.msgtype)))
    msgs = got["/inhand/in_hand"]
    assert len(msgs) == 10 and msgs[0][1].header.frame_id == "gripper"
    np.testing.assert_allclose([t for t, _ in msgs], np.round(stamps * 1e9), atol=1)
    xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for _, m in msgs])
    np.testing.assert_allclose(xy * 1e3, poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(msgs[3][1].pose.covariance, ros_covariance(covs[3], poses[3, 2]))
    assert got["/inhand/world"][0][1].header.frame_id == "world"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_pose_bag_loads_in_evo(tmp_path):
    pytest.importorskip("evo")
    pytest.importorskip("rosbags")
    from evo.tools import file_interface
    from rosbags.rosbag2 import Reader

    stamps, poses, covs = _track(n=8)
    path = write_pose_bag(tmp_path / "p", {"/est": PoseTrack(stamps, poses, covs)}, ros=2)
    with Reader(path) as reader:
        traj = file_interface.read_bag_trajectory(reader, "/est")
    np.testing.assert_allclose(traj.positions_xyz[:, :2] * 1e3, poses[:, :2], atol=1e-6)


def test_bad_inputs_name_the_field(tmp_path):
    with pytest.raises(ExportError, match=r"expected stamps \(T,\) and poses \(T, 3\)"):
        PoseTrack(np.zeros(3), np.zeros((3, 2)))
    with pytest.raises(ExportError, match="finite"):
        tum_text(np.zeros(1), np.full((1, 3), np.nan))
    with pytest.raises(ExportError, match="must end in '.bag'"):
        write_pose_bag(tmp_path / "x", {}, ros=1)
