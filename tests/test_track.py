"""Offline tracking (``inhand track``): exports, plots, metrics, and the same result from a bag.

``fusion.api.InHandTracker`` is written by another engineer; until it lands, the pipeline is
tested with :class:`FrameTracker`, a deterministic test double of its step API whose output
depends on every input (frames, gripper poses, stamps), so a bag round trip that changed any
input would change the track.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass

import numpy as np
import pytest

from eval.cli import main
from eval.export import read_tum
from eval.importers.mapping import load_mapping
from eval.importers.rosbag_streams import sensor_meta
from eval.metrics import ate
from eval.offline import (GraspTrack, TrackError, _estimate, references, run_track,
                          track_sequence)
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.frames import pose_changes
from fusion.types import PoseEstimate


@dataclass(frozen=True)
class State:
    in_hand: PoseEstimate
    world: PoseEstimate
    alpha: float


class FrameTracker:
    """Test double of the InHandTracker step API: in-hand pose from image statistics."""

    def start(self, *, pre_grasp_pose, covariance, gripper_pose=None, stamp=0.0, camera=None, tactile=None):
        self.q0 = se2.between(gripper_pose, pre_grasp_pose)
        self.cov, self.t0 = np.asarray(covariance), stamp
        return self._state(camera, tactile, gripper_pose, stamp)

    def step(self, *, camera, tactile, gripper_pose, stamp):
        self.cov = self.cov + np.diag([0.05, 0.05, 1e-4])
        return self._state(camera, tactile, gripper_pose, stamp)

    def _state(self, camera, tactile, gripper_pose, stamp):
        d = np.array([camera.mean() / 50.0, tactile.mean() / 50.0, 0.01 * (stamp - self.t0)])
        q = se2.compose(self.q0, d)
        return State(PoseEstimate(q, self.cov, stamp),
                     PoseEstimate(se2.compose(gripper_pose, q), self.cov, stamp),
                     alpha=float(camera[0, 0]) / 255.0)


def grasp(name: str = "g", length: int = 16, seed: int = 0) -> Sequence:
    rng = np.random.default_rng(seed)
    t = np.arange(length) / 15.0
    g = np.column_stack([300 + 12 * t, -40 + 5 * np.sin(3 * t), 0.2 + 0.3 * t])
    return Sequence(name, t, camera=rng.integers(0, 256, (length, 80, 120), dtype=np.uint8),
                    tactile=rng.integers(0, 256, (length, 160, 120), dtype=np.uint8),
                    gripper_poses=g, ground_truth=pose_changes(g),
                    pregrasp_pose=g[0] + np.array([3.0, -2.0, 0.05]), pregrasp_cov=np.diag([4.0, 4.0, 0.01]),
                    meta={"object": "box", "source": "test",
                          "sensor": sensor_meta(load_mapping(None), (80, 120), (160, 120))})


def _dataset(tmp_path, seqs):
    ds = Dataset.create(tmp_path / "ds")
    for s in seqs:
        ds.add(s)
    return ds


def test_run_track_writes_exports_plots_and_metrics(tmp_path):
    ds = _dataset(tmp_path, [grasp("a"), grasp("b", seed=1)])
    metrics = run_track(ds, ds.names, lambda seq: FrameTracker(), tmp_path / "run",
                        config={"tracker": "double"}, bag_format="mcap", progress=False)
    run = tmp_path / "run"
    assert json.loads((run / "config.json").read_text()) == {"tracker": "double",
                                                             "resolved": {"class": "FrameTracker", "estimators": []}}
    assert json.loads((run / "metrics.json").read_text())["grasps"]["a"]["steps"] == 16
    for name in ("a", "b"):
        folder = run / "grasps" / name
        for f in ("in_hand.tum", "world.tum", "in_hand.csv", "world.csv", "in_hand_reference.tum",
                  "world_reference.tum", "trajectory.png", "track.npz"):
            assert (folder / f).stat().st_size > 0, f
    seq = ds.load("a")
    track = track_sequence(FrameTracker(), seq)
    refs = references(seq)
    # the metrics are our ATE of the exported estimate against the paper's ground truth
    assert metrics["grasps"]["a"]["in_hand"]["ate_trans_mm"] == pytest.approx(ate(track.in_hand, refs["in_hand"]).trans_rmse)
    _, tum = read_tum(run / "grasps" / "a" / "in_hand.tum")
    np.testing.assert_allclose(tum[:, :2], track.in_hand[:, :2], atol=1e-5)
    assert metrics["grasps"]["a"]["mean_alpha"] == pytest.approx(seq.camera[:, 0, 0].mean() / 255.0)
    # world reference: the object stays where the pre-grasp estimate put it (gripper moves, paper set-up)
    np.testing.assert_allclose(refs["world"], np.broadcast_to(seq.pregrasp_pose, refs["world"].shape), atol=1e-9)
    assert set(metrics["pooled"]) == {"in_hand", "world"} and metrics["pooled"]["in_hand"]["steps"] == 32
    if importlib.util.find_spec("rosbags"):
        from rosbags.highlevel import AnyReader

        with AnyReader([run / "poses"]) as r:
            assert sorted(r.topics) == ["/inhand/a/in_hand", "/inhand/a/world", "/inhand/b/in_hand", "/inhand/b/world"]


def test_track_on_imported_bag_reproduces_original(tmp_path, monkeypatch, capsys):
    """inhand track --data BAG gives the same track as tracking the original sequence."""
    pytest.importorskip("rosbags")
    from eval.commands import ros as ros_cmd
    from eval.export_sensors import write_sequence_bag

    seq = grasp("orig", length=20)
    ds = _dataset(tmp_path, [seq])
    original = run_track(ds, ds.names, lambda s: FrameTracker(), tmp_path / "run0", config={},
                         bag_format="none", progress=False)
    bag = write_sequence_bag(tmp_path / "rec.bag", seq, ros=1)
    mapping = tmp_path / "map.yaml"
    mapping.write_text("camera_topic: /camera/image_raw\ntactile_topic: /tactile/image_raw\n"
                       f"pose_topic: /gripper/pose\nrate_hz: 15\npregrasp_pose: {seq.pregrasp_pose.tolist()}\n"
                       "pregrasp_sigma: [2.0, 2.0, 0.1]\n")
    monkeypatch.setattr(ros_cmd, "tracker_factory", lambda **kw: (lambda s: FrameTracker()))
    code = main(["track", "--data", str(bag), "--mapping", str(mapping), "--out", str(tmp_path / "run1"),
                 "--estimators", "optical_flow", "--bag-format", "ros1"])
    assert code == 0, capsys.readouterr().err
    assert "1 grasp(s) tracked, in-hand ATE" in capsys.readouterr().out
    got = json.loads((tmp_path / "run1" / "metrics.json").read_text())["grasps"]["rec_g000"]
    want = original["grasps"]["orig"]
    for kind in ("in_hand", "world"):
        for key in ("ate_trans_mm", "ate_rot_deg", "rpe_trans_mm", "anees"):
            assert got[kind][key] == pytest.approx(want[kind][key], rel=1e-6, abs=1e-9), (kind, key)
    a = np.load(tmp_path / "run0" / "grasps" / "orig" / "track.npz")
    b = np.load(tmp_path / "run1" / "grasps" / "rec_g000" / "track.npz")
    np.testing.assert_allclose(b["in_hand"], a["in_hand"], atol=1e-9)
    np.testing.assert_allclose(b["world"], a["world"], atol=1e-9)
    assert (tmp_path / "run1" / "poses.bag").is_file()
    assert not (tmp_path / "run1" / "imported").exists() and not list((tmp_path / "run1").rglob("*.h5"))
    from eval.offline import _offsets_of_run  # `export RUN` restores the bag's ROS time

    assert _offsets_of_run(tmp_path / "run1") == {"rec_g000": 1_700_000_000_000_000_000}


def test_export_command_from_dataset_and_run(tmp_path, capsys):
    ds = _dataset(tmp_path, [grasp("a")])
    run_track(ds, ds.names, lambda s: FrameTracker(), tmp_path / "run", config={"data": str(ds.root)},
              bag_format="none", progress=False)
    assert main(["export", str(ds.root), "--out", str(tmp_path / "gt"), "--formats", "tum,csv"]) == 0
    _, ref = read_tum(tmp_path / "gt" / "a" / "in_hand.tum")
    np.testing.assert_allclose(ref[:, :2], references(ds.load("a"))["in_hand"][:, :2], atol=1e-5)
    formats = ["tum,csv,bag"] if importlib.util.find_spec("rosbags") else ["tum,csv"]
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "ex"), "--formats", *formats]) == 0
    assert (tmp_path / "ex" / "a" / "world.csv").read_text().startswith("stamp_s,x_mm,y_mm,theta_rad,var_x_mm2")
    assert main(["export", str(tmp_path), "--out", str(tmp_path / "x")]) == 1
    assert "neither a dataset" in capsys.readouterr().err


def test_state_adapter_and_errors(tmp_path, capsys):
    from eval.commands import ros as ros_cmd

    est = PoseEstimate(np.array([1.0, 2.0, 0.1]), np.eye(3), 0.0)

    @dataclass
    class Flat:
        in_hand_pose: np.ndarray
        in_hand_covariance: np.ndarray

    pose, cov = _estimate(Flat(est.pose, est.covariance), "in_hand")
    np.testing.assert_array_equal(pose, est.pose)
    with pytest.raises(TrackError, match="has no world pose and covariance"):
        _estimate(Flat(est.pose, est.covariance), "world")
    ds = _dataset(tmp_path, [grasp("a")])
    assert main(["track", str(ds.root), "--out", str(tmp_path / "r"), "--tracker", "kalman"]) == 2  # a choice: usage
    assert "'kalman' is not one of" in capsys.readouterr().err
    with pytest.raises(TrackError, match="--tracker 'kalman': expected graph or ekf"):
        ros_cmd.tracker_factory(tracker="kalman", checkpoint=None, estimators=["optical_flow"])
    assert main(["track", "--out", str(tmp_path / "r")]) == 2  # no input
    assert "missing input DATA" in capsys.readouterr().err
    assert main(["track", str(ds.root), "--data", str(ds.root), "--out", str(tmp_path / "r")]) == 2
    assert "give DATA or --data, not both" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "r"), "--estimators", "sonar"]) == 1
    assert "unknown estimator 'sonar'" in capsys.readouterr().err
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "r"), "--checkpoint", str(tmp_path)]) == 1
    assert "no checkpoint" in capsys.readouterr().err
    assert isinstance(track_sequence(FrameTracker(), ds.load("a")), GraspTrack)


needs_api = pytest.mark.skipif(importlib.util.find_spec("fusion.api") is None,
                               reason="fusion.api.InHandTracker not written yet (tracker issue)")


@needs_api
@pytest.mark.parametrize("tracker", ["graph", "ekf"])
def test_cli_track_bag_reproduces_dataset_with_real_tracker(tmp_path, capsys, tracker):
    """The real tracker and a classical estimator: ``--data BAG`` equals ``--data DATASET``."""
    pytest.importorskip("rosbags")
    from eval.export_sensors import write_sequence_bag

    seq = grasp("orig", length=12)
    ds = _dataset(tmp_path, [seq])
    args = ["--tracker", tracker, "--estimators", "tactile_slip", "--bag-format", "none"]
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "r0"), *args]) == 0, capsys.readouterr().err
    bag = write_sequence_bag(tmp_path / "rec", seq, ros=2, storage="mcap")
    mapping = tmp_path / "map.yaml"
    mapping.write_text("camera_topic: /camera/image_raw\ntactile_topic: /tactile/image_raw\n"
                       f"pose_topic: /gripper/pose\npregrasp_pose: {seq.pregrasp_pose.tolist()}\n"
                       "pregrasp_sigma: [2.0, 2.0, 0.1]\n")
    assert main(["track", "--data", str(bag), "--mapping", str(mapping), "--out", str(tmp_path / "r1"), *args]) == 0
    a = np.load(tmp_path / "r0" / "grasps" / "orig" / "track.npz")
    b = np.load(tmp_path / "r1" / "grasps" / "rec_g000" / "track.npz")
    for key in ("in_hand", "in_hand_cov", "world", "world_cov"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-6, atol=1e-6, err_msg=key)
    metrics = json.loads((tmp_path / "r1" / "metrics.json").read_text())
    assert np.isfinite(metrics["grasps"]["rec_g000"]["in_hand"]["ate_trans_mm"])
    resolved = json.loads((tmp_path / "r1" / "config.json").read_text())["resolved"]
    assert resolved["estimators"][0]["name"] == "tactile_slip" and resolved["estimators"][0]["config"]
    assert resolved["backend"]["class"] == {"graph": "FactorGraphTracker", "ekf": "EKFTracker"}[tracker]


@needs_api
def test_cli_track_pin_start(tmp_path, capsys):
    """``--pin-start`` is the graph's default, ``--no-pin-start`` the start as a variable: each
    recorded in the resolved config, the tracks within rounding of each other on a short grasp;
    either flag with ``--tracker ekf`` is one line and exit code 1."""
    ds = _dataset(tmp_path, [grasp("orig", length=12)])
    args = ["--estimators", "tactile_slip", "--bag-format", "none"]
    for out, extra in (("r0", ["--no-pin-start"]), ("r1", []), ("r3", ["--pin-start"])):
        assert main(["track", str(ds.root), "--out", str(tmp_path / out), *args, *extra]) == 0, capsys.readouterr().err
    a, b = (np.load(tmp_path / r / "grasps" / "orig" / "track.npz") for r in ("r0", "r1"))
    np.testing.assert_allclose(b["in_hand"], a["in_hand"], atol=1e-4)
    for r, want in (("r0", False), ("r1", True), ("r3", True)):
        cfg = json.loads((tmp_path / r / "config.json").read_text())
        assert cfg["pin_start"] is want and cfg["resolved"]["backend"]["pin_start"] is want
    c = np.load(tmp_path / "r3" / "grasps" / "orig" / "track.npz")
    assert np.array_equal(c["in_hand"], b["in_hand"])
    for flag in ("--pin-start", "--no-pin-start"):
        capsys.readouterr()
        assert main(["track", str(ds.root), "--out", str(tmp_path / "r2"), *args, "--tracker", "ekf", flag]) == 1
        assert f"{flag}: applies to --tracker graph" in capsys.readouterr().err
        assert not (tmp_path / "r2").exists()


@needs_api
@pytest.mark.slow
def test_simulated_grasps_through_a_sensor_bag_track_identically(tmp_path, capsys):
    """Simulator -> ``export --formats sensorbag`` -> ``track --data BAG`` (with the calibration
    in the mapping file) gives the same in-hand track as ``track --data DATASET``."""
    pytest.importorskip("rosbags")
    import yaml

    from estimators.calibration import sensor_with_default
    from eval.sim.config import preset
    from eval.sim.generate import generate

    cfg = preset("small")
    motion = cfg.motion.model_copy(update={"counts": {"translation": 1, "rotation": 1, "combined": 1},
                                           "train_counts": {"translation": 0, "rotation": 0, "combined": 0}})
    ds = generate(cfg.model_copy(update={"objects": ["tape_a", "box_a"], "motion": motion}),
                  tmp_path / "sim", seed=0)
    assert main(["export", str(ds.root), "--out", str(tmp_path / "x"), "--formats", "sensorbag",
                 "--bag-format", "mcap"]) == 0
    mapping = {"camera_topic": "/camera/image_raw", "tactile_topic": "/tactile/image_raw",
               "pose_topic": "/gripper/pose", "grasp_topic": "/gripper/closed",
               "pregrasp_topic": "/object/pregrasp",
               # the store's sensor as its grasps are calibrated (a mapping section replaces the
               # bag's whole section, covariance_calibration included: "sim" here)
               "sensor": sensor_with_default(ds.meta(ds.names[0]))}
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(mapping))
    args = ["--tracker", "graph", "--estimators", "tactile_slip", "--bag-format", "none"]
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "direct"), *args]) == 0
    assert main(["track", "--data", str(tmp_path / "x" / "sensors"), "--mapping", str(tmp_path / "m.yaml"),
                 "--out", str(tmp_path / "bag"), *args]) == 0, capsys.readouterr().err
    assert not (tmp_path / "bag" / "imported").exists()  # streamed: no HDF5 copy
    streamed = sorted(p.name for p in (tmp_path / "bag" / "grasps").iterdir())
    assert len(streamed) == len(ds) == 6
    for name, got in zip(ds.names, streamed):
        a = np.load(tmp_path / "direct" / "grasps" / name / "track.npz")
        b = np.load(tmp_path / "bag" / "grasps" / got / "track.npz")
        np.testing.assert_allclose(b["in_hand"], a["in_hand"], atol=1e-9)
        np.testing.assert_allclose(b["in_hand_cov"], a["in_hand_cov"], atol=1e-9)
