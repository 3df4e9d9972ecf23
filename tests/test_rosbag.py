"""ROS bag import: real bags written with rosbags (ROS 1, ROS 2 sqlite3 and mcap) read back."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")

from eval.cli import main  # noqa: E402
from eval.export import BagWriter  # noqa: E402
from eval.export_sensors import (compressed_message, image_message, pose_stamped,  # noqa: E402
                                 write_sequence_bag)
from eval.importers import rosbag_decode as rd  # noqa: E402
from eval.importers.mapping import MappingError, load_mapping  # noqa: E402
from eval.importers.rosbag import import_bag  # noqa: E402
from eval.sequence import Sequence  # noqa: E402
from eval.store import Dataset  # noqa: E402
from eval.validate import validate_dataset  # noqa: E402
from fusion.frames import pose_changes  # noqa: E402

TOPICS = dict(camera_topic="/camera/image_raw", tactile_topic="/tactile/image_raw",
              pose_topic="/gripper/pose")
START = 1_700_000_000_000_000_000


def recorded(length: int = 40, seed: int = 3, tactile_rgb: bool = False) -> Sequence:
    """A seeded 30 Hz recording at the paper's image sizes with a smooth gripper motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(length) / 30.0
    grippers = np.column_stack([400 + 20 * t + 3 * np.sin(5 * t), -150 + 10 * t, 0.3 + 0.4 * t])
    tshape = (length, 160, 120, 3) if tactile_rgb else (length, 160, 120)
    return Sequence(name="rec", stamps=t,
                    camera=rng.integers(0, 256, (length, 80, 120), dtype=np.uint8),
                    tactile=rng.integers(0, 256, tshape, dtype=np.uint8),
                    gripper_poses=grippers, ground_truth=pose_changes(grippers))


@pytest.mark.parametrize("ros,storage", [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")])
def test_round_trip_frames_and_ground_truth(tmp_path, ros, storage):
    seq = recorded()
    bag = write_sequence_bag(tmp_path / ("rec.bag" if ros == 1 else "rec"), seq, ros=ros,
                             storage=storage)
    report = import_bag(bag, tmp_path / "ds", load_mapping(None, **TOPICS))
    assert report.sequences == ("rec_g000",) and report.dropped == 0
    # a bag without calibration topics: one warning per default used, nothing else
    assert all(" in the bag (" in w and "; using " in w for w in report.warnings), report.warnings
    ds = Dataset.open(tmp_path / "ds")
    got = ds.load("rec_g000")
    # 30 Hz -> 15 Hz keeps every second frame exactly (paper Sec. IV-B)
    np.testing.assert_array_equal(got.camera, seq.camera[::2])
    np.testing.assert_array_equal(got.tactile, seq.tactile[::2])
    np.testing.assert_allclose(got.stamps, seq.stamps[::2], atol=1e-9)
    np.testing.assert_allclose(got.gripper_poses, seq.gripper_poses[::2], atol=1e-9)
    np.testing.assert_allclose(got.ground_truth, pose_changes(seq.gripper_poses[::2]), atol=1e-9)
    np.testing.assert_allclose(got.pregrasp_pose, seq.gripper_poses[0], atol=1e-9)
    assert got.meta["source"] == "bag" and got.meta["stamp_offset_ns"] == START
    sensor = got.meta["sensor"]  # the folder importer's centred geometry: 0.25 mm per camera pixel
    assert sensor["camera"]["height"] == 80 and sensor["tactile"]["width"] == 120
    assert sensor["camera"]["hand_from_image"][0][0] == pytest.approx(0.25)
    assert sensor["tactile"]["mm_per_px"] == pytest.approx(0.0295) and sensor["tactile"]["channels"] == 1
    assert validate_dataset(tmp_path / "ds") == []


def test_compressed_rgb_tactile_and_resize(tmp_path):
    seq = recorded(length=20, tactile_rgb=True)
    bag = write_sequence_bag(tmp_path / "c.bag", seq, ros=1, compressed=True)
    own = {"height": 40, "width": 60, "fx": 55.0, "hand_from_image": [[0.5, 0, -15], [0, 0.5, -10]]}
    m = load_mapping(None, **TOPICS, tactile_channels=3, camera_size=(40, 60), rate_hz=30,
                     sensor={"camera": own})
    import_bag(bag, tmp_path / "ds", m)
    got = Dataset.open(tmp_path / "ds").load("c_g000")
    assert got.meta["sensor"]["camera"] == own and got.meta["sensor"]["tactile"]["channels"] == 3
    np.testing.assert_array_equal(got.tactile, seq.tactile)  # png is lossless, RGB order kept
    assert got.camera.shape == (20, 40, 60)
    from common.preprocess import resize
    np.testing.assert_array_equal(got.camera, resize(seq.camera, (40, 60)))


def test_tf_chain_with_static_link(tmp_path):
    """world -> base (static, /tf_static) -> tool0 (dynamic at 60 Hz on /tf): planar chain."""
    seq = recorded(length=30)
    base = np.array([50.0, -20.0, 0.5])  # world -> base, mm / rad
    from fusion import se2
    t_fine = np.arange(60) / 60.0
    g_fine = np.column_stack([np.interp(t_fine, seq.stamps, seq.gripper_poses[:, i]) for i in range(3)])
    local = se2.between(base[None], g_fine)  # base -> tool0 so that world -> tool0 = g
    with BagWriter(tmp_path / "tf.bag", ros=1) as w:
        cam, tac = (w.connection(t, "sensor_msgs/msg/Image") for t in TOPICS.values() if "image" in t)
        tf, tfs = w.connection("/tf", "tf2_msgs/msg/TFMessage"), w.connection("/tf_static", "tf2_msgs/msg/TFMessage")
        w.write(tfs, START, _tf(w, START, "world", "base", base))
        for i, t in enumerate(START + np.round(seq.stamps * 1e9).astype(np.int64)):
            w.write(cam, t, image_message(w, t, seq.camera[i]))
            w.write(tac, t, image_message(w, t, seq.tactile[i]))
        for j, t in enumerate(START + np.round(t_fine * 1e9).astype(np.int64)):
            w.write(tf, t, _tf(w, t, "base", "tool0", local[j]))
    m = load_mapping(None, camera_topic=TOPICS["camera_topic"], tactile_topic=TOPICS["tactile_topic"],
                     pose_topic="/tf", pose_frame="world:tool0")
    import_bag(tmp_path / "tf.bag", tmp_path / "ds", m)
    got = Dataset.open(tmp_path / "ds").load("tf_g000")
    np.testing.assert_allclose(got.gripper_poses, seq.gripper_poses[::2][: got.length], atol=1e-6)
    assert got.length == 15


def _tf(w, t_ns, parent, child, pose):
    T = w.types
    q = [0.0, 0.0, np.sin(pose[2] / 2), np.cos(pose[2] / 2)]
    tr = T["geometry_msgs/msg/TransformStamped"](
        header=w.header(int(t_ns), parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=pose[0] / 1e3, y=pose[1] / 1e3, z=0.2),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
    return T["tf2_msgs/msg/TFMessage"](transforms=[tr])


def _state_bag(path, seq, states, msgtype="std_msgs/msg/Bool", ros=2):
    """The recording plus a gripper-state topic with one message per frame."""
    with BagWriter(path, ros=ros) as w:
        cam, tac = w.connection(TOPICS["camera_topic"], "sensor_msgs/msg/Image"), w.connection(TOPICS["tactile_topic"], "sensor_msgs/msg/Image")
        pose, grip = w.connection(TOPICS["pose_topic"], "geometry_msgs/msg/PoseStamped"), w.connection("/gripper/state", msgtype)
        for i, t in enumerate(START + np.round(seq.stamps * 1e9).astype(np.int64)):
            w.write(cam, t, image_message(w, t, seq.camera[i]))
            w.write(tac, t, image_message(w, t, seq.tactile[i]))
            w.write(pose, t, pose_stamped(w, t, seq.gripper_poses[i]))
            if msgtype.endswith("Bool"):
                msg = w.types[msgtype](data=bool(states[i]))
            else:
                msg = w.types[msgtype](header=w.header(t, ""), name=["left", "right"],
                                       position=np.array([states[i], states[i]]),
                                       velocity=np.zeros(0), effort=np.zeros(0))
            w.write(grip, t, msg)
    return path


def test_grasps_from_bool_topic_jointstate_and_times(tmp_path):
    seq = recorded(length=40)
    closed = np.zeros(40, bool)
    closed[4:16] = closed[22:38] = True
    bag = _state_bag(tmp_path / "b", seq, closed)
    rep = import_bag(bag, tmp_path / "d1", load_mapping(None, **TOPICS, grasp_topic="/gripper/state"))
    assert rep.sequences == ("b_g000", "b_g001")
    ds = Dataset.open(tmp_path / "d1")
    first, second = ds.load("b_g000"), ds.load("b_g001")
    np.testing.assert_allclose(first.stamps, seq.stamps[4:16:2], atol=1e-9)  # closed 4..15
    np.testing.assert_allclose(second.ground_truth, pose_changes(seq.gripper_poses[22:38:2]), atol=1e-9)
    # width threshold: each finger 10 mm while closed, 40 mm open; summed joints < 0.03 m = grasped
    widths = np.where(closed, 0.01, 0.04)
    bag2 = _state_bag(tmp_path / "j", seq, widths, msgtype="sensor_msgs/msg/JointState")
    rep2 = import_bag(bag2, tmp_path / "d2", load_mapping(None, **TOPICS, grasp_topic="/gripper/state",
                                                         grasp_width_m=0.03, grasp_joints=["left", "right"]))
    assert rep2.lengths == rep.lengths
    rep3 = import_bag(bag, tmp_path / "d3", load_mapping(None, **TOPICS, grasps=[[0.1, 0.5]]))
    np.testing.assert_allclose(Dataset.open(tmp_path / "d3").load("b_g000").stamps, seq.stamps[3:16:2], atol=1e-9)
    assert rep3.lengths == (7,)


def test_decode_raw_encodings(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    gray = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    w = BagWriter(tmp_path / "unused.bag", ros=1)  # message factory only; never opened
    np.testing.assert_array_equal(rd.decode_raw(image_message(w, 1, rgb, encoding="rgb8")), rgb)
    np.testing.assert_array_equal(rd.decode_raw(image_message(w, 1, rgb, encoding="bgr8")), rgb)
    np.testing.assert_array_equal(rd.decode_raw(image_message(w, 1, gray, encoding="mono16")), gray)
    padded = image_message(w, 1, gray)  # rows padded to 8 bytes, as some drivers do
    rows = np.zeros((5, 8), np.uint8)
    rows[:, :7] = gray
    padded = type(padded)(header=padded.header, height=5, width=7, encoding="mono8", is_bigendian=0,
                          step=8, data=rows.ravel())
    np.testing.assert_array_equal(rd.decode_raw(padded), gray)
    big = type(padded)(header=padded.header, height=5, width=7, encoding="16UC1", is_bigendian=1,
                       step=14, data=(gray.astype(np.uint16) << 8).astype(">u2").view(np.uint8).ravel())
    np.testing.assert_array_equal(rd.decode_raw(big), gray)
    bgra = type(padded)(header=padded.header, height=5, width=7, encoding="bgra8", is_bigendian=0,
                        step=28, data=np.dstack([rgb[..., ::-1], gray]).ravel())
    np.testing.assert_array_equal(rd.decode_raw(bgra), rgb)
    jpeg = rd.decode_compressed(compressed_message(w, 1, np.repeat(np.repeat(gray, 8, 0), 8, 1), fmt="jpeg"))
    assert jpeg.shape == (40, 56) and np.abs(jpeg.astype(int) - np.repeat(np.repeat(gray, 8, 0), 8, 1)).mean() < 12


def test_mapping_file_and_errors(tmp_path):
    good = tmp_path / "map.yaml"
    good.write_text("camera_topic: /cam\ntactile_topic: /tac\npose_topic: /tf\n"
                    "pose_frame: base_link:tool0\nrate_hz: 10\ngrasps: [[0.5, 2.0]]\n")
    m = load_mapping(good, rate_hz=None, camera_topic="/override")
    assert m.camera_topic == "/override" and m.rate_hz == 10 and m.tf_frames == ("base_link", "tool0")
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera_topic: /cam\nrate_hz: -3\n")
    with pytest.raises(MappingError, match=r"bad\.yaml: field 'rate_hz'"):
        load_mapping(bad)
    bad.write_text("camera_topc: /cam\n")
    with pytest.raises(MappingError, match="field 'camera_topc'"):
        load_mapping(bad)
    bad.write_text("pose_frame: tool0\n")
    with pytest.raises(MappingError, match="parent:child"):
        load_mapping(bad)
    bad.write_text("- a list\n")
    with pytest.raises(MappingError, match="expected a mapping"):
        load_mapping(bad)
    with pytest.raises(MappingError, match="missing pose_topic"):
        load_mapping(None, camera_topic="/c", tactile_topic="/t").require_topics(where="x.bag")


def test_cli_import_bag_with_mapping_file(tmp_path, capsys):
    bag = write_sequence_bag(tmp_path / "rec", recorded(length=20), ros=2, storage="mcap")
    mapping = tmp_path / "map.yaml"
    mapping.write_text("".join(f"{k}: {v}\n" for k, v in TOPICS.items()) + "object: mug\n")
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "ds"), "--mapping", str(mapping)]) == 0
    assert "1 grasp(s), 10 steps at 15 Hz, 0 step(s) dropped" in capsys.readouterr().out
    assert Dataset.open(tmp_path / "ds").meta("rec_g000")["object"] == "mug"
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "ds"), "--mapping", str(mapping)]) == 1
    assert "output exists" in capsys.readouterr().err


@pytest.mark.real
def test_real_jpeg_frames_through_a_bag_match_the_folder_importer(tmp_path, real_data):
    """Real 640x480 JPEGs (Li et al. 2018 slip data) carried as CompressedImage in an mcap bag
    import to the same frames as the image-folder importer reads from the files."""
    from eval.importers.folder import FolderOptions, load_grasp, scan

    folder = real_data / "gelsight_camera_slip" / "object002_065_50"
    cam_files, tac_files = scan(folder, "external_img"), scan(folder, "gelsight_img")
    numbers = sorted(set(cam_files) & set(tac_files))
    with BagWriter(tmp_path / "real", ros=2, storage="mcap") as w:
        cam, tac = (w.connection(t, "sensor_msgs/msg/CompressedImage") for t in TOPICS.values() if "image" in t)
        pose = w.connection(TOPICS["pose_topic"], "geometry_msgs/msg/PoseStamped")
        CI = w.types["sensor_msgs/msg/CompressedImage"]
        for n in numbers:
            t = START + (n - numbers[0]) * 33_333_333
            for conn, files in ((cam, cam_files), (tac, tac_files)):
                data = np.frombuffer(files[n].read_bytes(), np.uint8)  # the file's own JPEG bytes
                w.write(conn, t, CI(header=w.header(t, "cam"), format="jpeg", data=data))
            w.write(pose, t, pose_stamped(w, t, np.array([500.0, 0.0, 0.0])))
    rep = import_bag(tmp_path / "real", tmp_path / "ds", load_mapping(None, **TOPICS, rate_hz=30))
    got = Dataset.open(tmp_path / "ds").load(rep.sequences[0])
    ref = load_grasp(folder, FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img",
                                           camera_size=(80, 120), tactile_size=(160, 120), fit=False))
    assert got.length == len(numbers) == ref.length
    assert got.meta["generator"]["camera_raw_shape"][:2] == [480, 640]
    # the folder importer resizes RGB then converts to gray, the bag importer the other way round:
    # the two orders differ only by rounding
    for a, b in ((got.camera, ref.camera), (got.tactile, ref.tactile)):
        diff = np.abs(a.astype(int) - b.astype(int))
        assert diff.mean() < 0.6 and diff.max() <= 3


@pytest.mark.parametrize("ros", [1, 2])
def test_camera_info_gives_calibrated_geometry(tmp_path, ros):
    """fx = 200 px at 160x240 -> 100 px at 80x120; Z = 100 mm gives 1 mm per pixel on the plane."""
    seq = recorded(length=6)
    big = np.repeat(np.repeat(seq.camera, 2, axis=1), 2, axis=2)  # recorded at 160x240
    with BagWriter(tmp_path / ("i.bag" if ros == 1 else "i"), ros=ros) as w:
        cam = w.connection(TOPICS["camera_topic"], "sensor_msgs/msg/Image")
        tac = w.connection(TOPICS["tactile_topic"], "sensor_msgs/msg/Image")
        pose = w.connection(TOPICS["pose_topic"], "geometry_msgs/msg/PoseStamped")
        info = w.connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo")
        k = np.array([200.0, 0, 119.5, 0, 200.0, 79.5, 0, 0, 1])
        fields = {"k": k, "d": np.zeros(5), "r": np.eye(3).ravel(), "p": np.zeros(12)}
        if ros == 1:
            fields = {key.upper(): v for key, v in fields.items()}
        roi = w.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        for i, t in enumerate(START + np.round(seq.stamps * 1e9).astype(np.int64)):
            w.write(cam, t, image_message(w, t, big[i]))
            w.write(tac, t, image_message(w, t, seq.tactile[i]))
            w.write(pose, t, pose_stamped(w, t, seq.gripper_poses[i]))
            w.write(info, t, w.types["sensor_msgs/msg/CameraInfo"](
                header=w.header(t, "cam"), height=160, width=240, distortion_model="plumb_bob",
                binning_x=0, binning_y=0, roi=roi, **fields))
    m = load_mapping(None, **TOPICS, camera_info_topic="/camera/camera_info", plane_distance_mm=100.0, rate_hz=30)
    rep = import_bag(w.path, tmp_path / "ds", m)
    cam_meta = Dataset.open(tmp_path / "ds").meta(rep.sequences[0])["sensor"]["camera"]
    assert (cam_meta["fx"], cam_meta["fy"], cam_meta["cx"], cam_meta["cy"]) == pytest.approx((100, 100, 59.5, 39.5))
    np.testing.assert_allclose(cam_meta["hand_from_image"], [[1.0, 0, -59.5], [0, 1.0, -39.5]])
    assert cam_meta["plane_distance_mm"] == 100.0


def test_dataset_sensor_bag_splits_back_into_grasps_with_pregrasp(tmp_path, capsys):
    """``inhand export DATA --formats sensorbag`` then ``import-bag --grasp-topic --pregrasp-topic``."""
    seqs = []
    for k in range(2):
        s = recorded(length=20 + 4 * k, seed=k)
        seqs.append(Sequence(f"s{k}", s.stamps[::2] * 1.0, s.camera[::2], s.tactile[::2],  # 15 Hz
                             s.gripper_poses[::2], pose_changes(s.gripper_poses[::2]),
                             pregrasp_pose=s.gripper_poses[0] + [4.0, -1.0, 0.1 * k],
                             pregrasp_cov=np.array([[4.0, 1.0, 0.01], [1.0, 9.0, 0.0], [0.01, 0.0, 0.003]])))
    ds = Dataset.create(tmp_path / "ds")
    for s in seqs:
        ds.add(s)
    assert main(["export", str(ds.root), "--out", str(tmp_path / "x"), "--formats", "sensorbag",
                 "--bag-format", "mcap"]) == 0
    mapping = tmp_path / "m.yaml"
    mapping.write_text("".join(f"{k}: {v}\n" for k, v in TOPICS.items())
                       + "grasp_topic: /gripper/closed\npregrasp_topic: /object/pregrasp\n")
    assert main(["import-bag", str(tmp_path / "x" / "sensors"), "--out", str(tmp_path / "back"),
                 "--mapping", str(mapping)]) == 0
    back = Dataset.open(tmp_path / "back")
    assert back.names == ["sensors_g000", "sensors_g001"]
    for orig, name in zip(seqs, back.names):
        got = back.load(name)
        np.testing.assert_array_equal(got.camera, orig.camera)
        np.testing.assert_allclose(got.ground_truth, orig.ground_truth, atol=1e-9)
        np.testing.assert_allclose(got.pregrasp_pose, orig.pregrasp_pose, atol=1e-9)
        np.testing.assert_allclose(got.pregrasp_cov, orig.pregrasp_cov, atol=1e-9)


def test_images_outside_grasps_are_not_kept(tmp_path, monkeypatch):
    from eval.importers import rosbag

    seq = recorded(length=40)
    closed = np.zeros(40, bool)
    closed[10:20] = True
    bag = _state_bag(tmp_path / "w", seq, closed)
    monkeypatch.setattr(rosbag, "WINDOW_MARGIN_NS", 0)
    streams = rosbag.read_bag(bag, load_mapping(None, **TOPICS, grasp_topic="/gripper/state"))
    np.testing.assert_array_equal(streams.camera.stamps_ns, START + np.round(seq.stamps[10:20] * 1e9))
    assert len(streams.tactile.stamps_ns) == 10 and streams.grasps_ns == [(int(streams.camera.stamps_ns[0]),
                                                                          int(streams.camera.stamps_ns[-1]))]
