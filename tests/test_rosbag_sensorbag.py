"""Round trip store -> sensor bag (ROS 1, ROS 2 sqlite3, ROS 2 mcap) -> import without a
mapping's sensor block: the same frames, stamps, calibration and pre-grasp pose."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")

from eval.export_sensors import write_dataset_bag  # noqa: E402
from eval.importers.mapping import load_mapping  # noqa: E402
from eval.importers.rosbag import import_bag  # noqa: E402
from eval.store import Dataset  # noqa: E402

from tests.faults.util import tiny  # noqa: E402

TOPICS = {"camera_topic": "/camera/image_raw", "tactile_topic": "/tactile/image_raw",
          "pose_topic": "/gripper/pose", "grasp_topic": "/gripper/closed"}
CALIBRATION = ("fx", "fy", "cx", "cy", "plane_distance_mm", "hand_from_image", "finger_rects")


def _grasp(name, seed, hw_cam=(30, 40), hw_tac=(36, 28)):
    """A grasp with a simulator-like calibration (pinhole camera, tactile 0.15 mm/px) at sizes
    that are not the importer's defaults, and a non-trivial pre-grasp estimate."""
    base = tiny(name, length=10, seed=seed)
    rng = np.random.default_rng(seed)
    cam = {"height": hw_cam[0], "width": hw_cam[1], "fx": 32.0, "fy": 32.0, "cx": 19.5, "cy": 14.5,
           "plane_distance_mm": 80.0, "hand_from_image": [[2.5, 0, -48.75], [0, 2.5, -36.25]],
           "finger_rects": [[5, 0, 35, 4], [5, 26, 35, 30]]}
    tac = {"height": hw_tac[0], "width": hw_tac[1], "channels": 1, "mm_per_px": 0.15,
           "hand_from_image": [[0.15, 0, -2.025], [0, 0.15, -2.625]], "markers": False}
    return type(base)(name=name, stamps=base.stamps + 0.25 * seed,
                      camera=rng.integers(0, 256, (10, *hw_cam), dtype=np.uint8),
                      tactile=rng.integers(0, 256, (10, *hw_tac), dtype=np.uint8),
                      gripper_poses=base.gripper_poses, ground_truth=base.ground_truth,
                      pregrasp_pose=np.array([120.0 + seed, -15.0, 0.3]),
                      pregrasp_cov=np.array([[4.0, 0.5, 0.0], [0.5, 3.0, 0.01], [0.0, 0.01, 0.02]]),
                      meta={"sensor": {"camera": cam, "tactile": tac}})


@pytest.mark.parametrize("ros, storage", [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")])
def test_sensor_bag_round_trip_keeps_everything(tmp_path, ros, storage):
    seqs = [_grasp("a", 0), _grasp("b", 1)]
    bag = write_dataset_bag(tmp_path / ("s.bag" if ros == 1 else "s"), seqs, ros=ros, storage=storage)
    rep = import_bag(bag, tmp_path / "ds", load_mapping(None, **TOPICS, rate_hz=15))
    assert not [w for w in rep.warnings if "no '" in w], rep.warnings  # every calibration topic found
    ds = Dataset.open(tmp_path / "ds")
    assert len(rep.sequences) == 2
    for seq, name in zip(seqs, rep.sequences):
        got = ds.load(name)
        np.testing.assert_array_equal(got.camera, seq.camera)
        np.testing.assert_array_equal(got.tactile, seq.tactile)
        np.testing.assert_allclose(got.stamps - got.stamps[0], seq.stamps - seq.stamps[0], atol=1e-9)
        np.testing.assert_allclose(got.gripper_poses, seq.gripper_poses, atol=1e-6)
        np.testing.assert_allclose(got.pregrasp_pose, seq.pregrasp_pose, atol=1e-6)
        np.testing.assert_allclose(got.pregrasp_cov, seq.pregrasp_cov, atol=1e-6)
        cam, tac = got.meta["sensor"]["camera"], got.meta["sensor"]["tactile"]
        for key in CALIBRATION:
            np.testing.assert_allclose(cam[key], seq.meta["sensor"]["camera"][key], atol=1e-9, err_msg=key)
        np.testing.assert_allclose(tac["hand_from_image"], seq.meta["sensor"]["tactile"]["hand_from_image"], atol=1e-12)
        assert tac["mm_per_px"] == pytest.approx(0.15) and tac["markers"] is False
        # the calibration each section asked for, written explicitly (undeclared: the default)
        assert cam["covariance_calibration"] == tac["covariance_calibration"] == "gelsight"


def test_missing_calibration_is_a_warning_naming_the_default(tmp_path):
    from eval.export_sensors import write_sequence_bag

    bag = write_sequence_bag(tmp_path / "plain.bag", _grasp("a", 0), ros=1)
    rep = import_bag(bag, tmp_path / "ds", load_mapping(None, **{k: v for k, v in TOPICS.items()
                                                                  if k != "grasp_topic"}))
    text = " ".join(rep.warnings)
    for topic in ("/camera/camera_info", "/tactile/camera_info", "/object/pregrasp",
                  "/camera/covariance_calibration", "/tactile/covariance_calibration"):
        assert f"no '{topic}' in the bag" in text
    assert "covariance calibration 'gelsight'" in text
    assert "tactile_mm_per_px" in text and "gripper pose at contact" in text


def test_mapping_entries_override_the_bag(tmp_path):
    seq = _grasp("a", 0)
    bag = write_dataset_bag(tmp_path / "s", [seq])
    tac = {"height": 36, "width": 28, "channels": 1, "mm_per_px": 0.5,
           "hand_from_image": [[0.5, 0, 0], [0, 0.5, 0]]}
    m = load_mapping(None, **TOPICS, sensor={"tactile": tac}, pregrasp_pose=(1.0, 2.0, 0.0))
    rep = import_bag(bag, tmp_path / "ds", m)
    got = Dataset.open(tmp_path / "ds").load(rep.sequences[0])
    assert got.meta["sensor"]["tactile"]["mm_per_px"] == 0.5
    np.testing.assert_allclose(got.pregrasp_pose, [1.0, 2.0, 0.0])


def test_tracked_back_without_sensor_block_gives_the_store_track(tmp_path, capsys):
    """``export --formats sensorbag`` then ``track --data BAG`` with a mapping of topics only:
    the in-hand track equals the store's (calibration, finger boxes and pre-grasp travel)."""
    import importlib.util

    import yaml

    from eval.cli import main

    if importlib.util.find_spec("fusion.api") is None:
        pytest.skip("fusion.api not available")
    ds = Dataset.create(tmp_path / "ds")
    for s in [_grasp("a", 0), _grasp("b", 1)]:
        ds.add(s)
    assert main(["export", str(ds.root), "--out", str(tmp_path / "x"), "--formats", "sensorbag",
                 "--bag-format", "mcap"]) == 0
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(TOPICS))
    args = ["--tracker", "ekf", "--estimators", "optical_flow,tactile_slip", "--bag-format", "none"]
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "direct"), *args]) == 0
    assert main(["track", "--data", str(tmp_path / "x" / "sensors"), "--mapping", str(tmp_path / "m.yaml"),
                 "--out", str(tmp_path / "bag"), *args]) == 0, capsys.readouterr().err
    streamed = sorted(p.name for p in (tmp_path / "bag" / "grasps").iterdir())  # no HDF5 copy
    for name, got in zip(ds.names, streamed):
        a = np.load(tmp_path / "direct" / "grasps" / name / "track.npz")
        b = np.load(tmp_path / "bag" / "grasps" / got / "track.npz")
        for key in ("in_hand", "in_hand_cov", "world"):
            np.testing.assert_allclose(b[key], a[key], atol=1e-6, err_msg=key)



TRACK_KEYS = ("in_hand", "in_hand_cov", "world", "world_cov")
TOPIC_ONLY_MAPPING = TOPICS  # no sensor block, no pre-grasp: everything else comes from the bag


def _track(data, out, args, mapping=None) -> None:
    from eval.cli import main

    extra = ["--mapping", str(mapping)] if mapping else []
    assert main(["track", "--data", str(data), "--out", str(out), *extra, *args]) == 0


def _track_both_ways(tmp_path, ds, direct, fmt: str, args: list[str]) -> dict[str, tuple]:
    """``track`` on ``ds``'s ``export --formats sensorbag`` bag with a mapping of topics only:
    grasp name -> (store track.npz in ``direct``, bag track.npz, store Sequence, imported one)."""
    import yaml

    from eval.cli import main

    (tmp_path / "m.yaml").write_text(yaml.safe_dump(TOPIC_ONLY_MAPPING))
    assert main(["export", str(ds.root), "--out", str(tmp_path / f"x{fmt}"), "--formats", "sensorbag",
                 "--bag-format", fmt]) == 0
    bag = next((tmp_path / f"x{fmt}").glob("sensors*"))
    _track(bag, tmp_path / fmt, args, mapping=tmp_path / "m.yaml")
    from eval.importers.mapping import load_mapping  # track streams the bag (no OUT/imported):
    from eval.importers.rosbag import import_bag  # the same grasps, imported for the comparison

    assert not (tmp_path / fmt / "imported").exists()
    import_bag(bag, tmp_path / f"imported{fmt}", load_mapping(tmp_path / "m.yaml"))
    imported = Dataset.open(tmp_path / f"imported{fmt}")
    assert len(imported.names) == len(ds.names)
    return {name: (np.load(direct / "grasps" / name / "track.npz"),
                   np.load(tmp_path / fmt / "grasps" / got / "track.npz"), ds.load(name), imported.load(got))
            for name, got in zip(ds.names, imported.names)}


def _assert_same(pairs: dict[str, tuple]) -> None:
    """Frames, stamps (from the grasp's first step), calibration, pre-grasp and track (1e-6 mm)."""
    for name, (a, b, seq, got) in pairs.items():
        assert got.length == seq.length, name  # no step lost
        np.testing.assert_array_equal(got.camera, seq.camera)
        np.testing.assert_array_equal(got.tactile, seq.tactile)
        np.testing.assert_allclose(got.stamps - got.stamps[0], seq.stamps - seq.stamps[0], atol=1e-9)
        np.testing.assert_allclose(got.pregrasp_pose, seq.pregrasp_pose, atol=1e-9)
        np.testing.assert_allclose(got.pregrasp_cov, seq.pregrasp_cov, atol=1e-9)
        for part in ("camera", "tactile"):
            want, have = seq.meta["sensor"][part], got.meta["sensor"][part]
            for key, value in want.items():
                np.testing.assert_allclose(have[key], value, atol=1e-9, err_msg=f"{name} {part}.{key}")
        for key in TRACK_KEYS:
            np.testing.assert_allclose(b[key], a[key], atol=1e-6, err_msg=f"{name} {key}")
        np.testing.assert_allclose(b["stamps"] - b["stamps"][0], a["stamps"] - a["stamps"][0], atol=1e-9)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """Two short simulated grasps (one object, translation and combined motion: real frames of
    the simulator, its calibration, finger boxes and pre-grasp noise)."""
    from eval.sim.config import MotionConfig, preset
    from eval.sim.generate import generate

    base = preset("small")
    cfg = base.model_copy(update={"objects": ["tape_a"], "motion": MotionConfig(
        counts={"translation": 1, "combined": 1}, train_counts={}, steps=12)})
    ds = generate(cfg, tmp_path_factory.mktemp("sim") / "ds", seed=0)
    direct = tmp_path_factory.mktemp("direct") / "track"
    _track(ds.root, direct, FAST_ARGS)
    return ds, direct


FAST_ARGS = ["--tracker", "ekf", "--estimators", "optical_flow,tactile_slip", "--bag-format", "none"]


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_simulated_store_round_trip_tracks_the_same(simulated, tmp_path, fmt):
    """Issue 16's round trip on simulated grasps, for each bag format: the in-hand and world
    track of the classical estimators (the imprint estimator and the camera flow, which
    read the calibration and the finger boxes) from the bag equal the store's."""
    ds, direct = simulated
    _assert_same(_track_both_ways(tmp_path, ds, direct, fmt, FAST_ARGS))


@pytest.mark.slow
def test_small_preset_round_trip_all_estimators_graph(tmp_path):
    """The larger check: two full-length grasps of ``simulate --preset small``, the default
    graph tracker with all four classical estimators, each bag format."""
    from eval.sim.config import MotionConfig, preset
    from eval.sim.generate import generate

    cfg = preset("small").model_copy(update={"objects": ["can_b"], "motion": MotionConfig(
        counts={"rotation": 1, "combined": 1}, train_counts={})})
    ds = generate(cfg, tmp_path / "ds", seed=0)
    args = ["--tracker", "graph", "--estimators", "optical_flow,tactile_slip,tactile_markers,tactile_icp",
            "--bag-format", "none"]
    _track(ds.root, tmp_path / "direct", args)
    for fmt in ("ros1", "ros2", "mcap"):
        _assert_same(_track_both_ways(tmp_path, ds, tmp_path / "direct", fmt, args))
