"""Bad bags: each case gives one clear error naming bag, topic and problem (or a counted
warning), and the output store is left exactly as it was."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from eval.cli import main  # noqa: E402
from eval.export import BagWriter  # noqa: E402
from eval.export_sensors import image_message, pose_stamped, write_sequence_bag  # noqa: E402
from eval.importers.mapping import load_mapping  # noqa: E402
from eval.importers.rosbag import BagImportError, import_bag  # noqa: E402
from eval.sequence import Sequence  # noqa: E402
from eval.store import Dataset  # noqa: E402
from fusion.frames import pose_changes  # noqa: E402

TOPICS = dict(camera_topic="/camera/image_raw", tactile_topic="/tactile/image_raw",
              pose_topic="/gripper/pose")
START = 1_700_000_000_000_000_000


def _seq(length: int = 20) -> Sequence:
    rng = np.random.default_rng(7)
    g = np.column_stack([np.linspace(0, 6, length), np.linspace(0, -3, length), np.linspace(0, 0.2, length)])
    return Sequence("rec", np.arange(length) / 30.0,
                    camera=rng.integers(0, 256, (length, 24, 32), dtype=np.uint8),
                    tactile=rng.integers(0, 256, (length, 32, 24), dtype=np.uint8),
                    gripper_poses=g, ground_truth=pose_changes(g))


MAP = load_mapping(None, **TOPICS, camera_size=(24, 32), tactile_size=(32, 24))


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def store(tmp_path) -> Path:
    """An existing imported store that a failed (overwriting) import must not touch."""
    out = tmp_path / "store"
    import_bag(write_sequence_bag(tmp_path / "good.bag", _seq(), ros=1), out, MAP)
    return out


def _fails(bag, store, match, mapping=MAP) -> BagImportError:
    before = _snapshot(store)
    with pytest.raises(BagImportError, match=match) as info:
        import_bag(bag, store, mapping, overwrite=True)
    assert _snapshot(store) == before
    assert not [p for p in store.parent.iterdir() if p.name.startswith(".tmp-")]
    assert str(bag) in str(info.value)
    return info.value


def _custom_bag(path, seq, *, cam_ns=None, tac_every=1, encoding="mono8", cam_type=None,
                cam_frames=None, ros=1):
    cam_ns = START + np.round(seq.stamps * 1e9).astype(np.int64) if cam_ns is None else cam_ns
    with BagWriter(path, ros=ros) as w:
        ctype = cam_type or "sensor_msgs/msg/Image"
        cam = w.connection(TOPICS["camera_topic"], ctype)
        tac = w.connection(TOPICS["tactile_topic"], "sensor_msgs/msg/Image")
        pose = w.connection(TOPICS["pose_topic"], "geometry_msgs/msg/PoseStamped")
        for i, t in enumerate(cam_ns):  # header stamp t, received on the regular clock t_reg
            t_reg = START + int(round(seq.stamps[i] * 1e9))
            frames = cam_frames if cam_frames is not None else seq.camera
            if ctype == "std_msgs/msg/String":
                w.write(cam, t_reg, w.types[ctype](data="not an image"))
            else:
                msg = image_message(w, int(t), frames[i])
                if encoding != "mono8":
                    msg = type(msg)(header=msg.header, height=msg.height, width=msg.width,
                                    encoding=encoding, is_bigendian=0, step=msg.step, data=msg.data)
                w.write(cam, t_reg, msg)
            if i % tac_every == 0:
                w.write(tac, t_reg, image_message(w, t_reg, seq.tactile[i]))
            w.write(pose, t_reg, pose_stamped(w, t_reg, seq.gripper_poses[i]))
    return path


@pytest.mark.parametrize("ros,storage", [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")])
def test_truncated_bag(tmp_path, store, ros, storage):
    bag = write_sequence_bag(tmp_path / ("t.bag" if ros == 1 else "t"), _seq(), ros=ros, storage=storage)
    data = bag if ros == 1 else next(p for p in bag.iterdir() if p.name != "metadata.yaml")
    with open(data, "r+b") as f:
        f.truncate(data.stat().st_size * 2 // 3)
    _fails(bag, store, "corrupt or truncated")


def test_not_a_bag(tmp_path, store):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    _fails(junk, store, "cannot open bag")
    folder = tmp_path / "folder"
    folder.mkdir()
    _fails(folder, store, "metadata.yaml")


def test_missing_topic(tmp_path, store):
    bag = write_sequence_bag(tmp_path / "m.bag", _seq(), ros=1)
    m = load_mapping(None, **{**TOPICS, "tactile_topic": "/gelsight/image"})
    err = _fails(bag, store, "tactile topic '/gelsight/image' not in the bag", mapping=m)
    assert "/camera/image_raw" in str(err)  # lists what the bag has


def test_unknown_message_type(tmp_path, store):
    bag = _custom_bag(tmp_path / "u.bag", _seq(), cam_type="std_msgs/msg/String")
    _fails(bag, store, "camera topic '/camera/image_raw' has message type 'std_msgs/msg/String'")
    good = write_sequence_bag(tmp_path / "g2.bag", _seq(), ros=1)
    image_as_pose = load_mapping(None, **{**TOPICS, "pose_topic": "/tactile/image_raw"})
    _fails(good, store, "pose topic '/tactile/image_raw' has message type 'sensor_msgs/msg/Image', "
           "expected one of geometry_msgs/msg/PoseStamped", mapping=image_as_pose)


def test_unexpected_image_encoding(tmp_path, store):
    bag = _custom_bag(tmp_path / "e.bag", _seq(), encoding="yuv422")
    _fails(bag, store, r"camera topic '/camera/image_raw': image encoding 'yuv422' not supported")


def test_image_size_changes(tmp_path, store):
    seq = _seq()
    frames = [f if i < 5 else np.zeros((12, 16), np.uint8) for i, f in enumerate(seq.camera)]
    bag = _custom_bag(tmp_path / "s.bag", seq, cam_frames=frames)
    _fails(bag, store, r"message 5 is 12x16 px, earlier ones 24x32")


def test_streams_with_different_rates_warn_with_count(tmp_path):
    seq = _seq(length=30)
    bag = _custom_bag(tmp_path / "r.bag", seq, tac_every=3)  # tactile at 10 Hz, camera at 30 Hz
    rep = import_bag(bag, tmp_path / "out", load_mapping(None, **TOPICS, camera_size=(24, 32),
                                                         tactile_size=(32, 24), sync_tolerance_s=0.01))
    # 15 camera steps (every 2nd frame); tactile exists at frames 0, 3, 6, ...: steps 0, 6, 12... match
    assert rep.lengths == (5,) and rep.dropped == 10
    assert any("10 of 15 step(s) dropped: 10 without a tactile frame" in w for w in rep.warnings)
    got = Dataset.open(tmp_path / "out").load("r_g000")
    np.testing.assert_array_equal(got.camera, seq.camera[0:30:6])


def test_out_of_order_and_duplicate_stamps_warn(tmp_path, capsys):
    seq = _seq()
    ns = START + np.round(seq.stamps * 1e9).astype(np.int64)
    header = ns.copy()
    header[[3, 4]] = header[[4, 3]]  # two camera frames written in the wrong order ...
    frames = seq.camera.copy()
    frames[[3, 4]] = frames[[4, 3]]  # ... with their own stamps, so sorting restores them
    header[10] = header[9]  # and one duplicate stamp
    bag = _custom_bag(tmp_path / "o.bag", seq, cam_ns=header, cam_frames=frames)
    code = main(["import-bag", str(bag), "--out", str(tmp_path / "out"), "--rate", "30",
                 *[f"--{k.replace('_', '-')}={v}" for k, v in TOPICS.items()],
                 "--mapping", str(_sizes(tmp_path))])
    err = capsys.readouterr().err
    assert code == 0
    assert "1 message(s) out of order by stamp (sorted)" in err
    assert "1 message(s) with a duplicate stamp dropped" in err
    # the dropped duplicate leaves a gap: the 30 Hz grid takes frame 9 twice, used once
    assert "camera is slower than 30.0 Hz: 1 repeated frame(s) not used" in err
    got = Dataset.open(tmp_path / "out").load("o_g000")
    keep = [i for i in range(20) if i != 10]
    np.testing.assert_array_equal(got.camera, seq.camera[keep])


def _sizes(tmp_path: Path) -> Path:
    path = tmp_path / "sizes.yaml"
    path.write_text("camera_size: [24, 32]\ntactile_size: [32, 24]\n")
    return path


def test_cli_error_is_one_line_and_store_untouched(tmp_path, store, capsys):
    bag = write_sequence_bag(tmp_path / "c.bag", _seq(), ros=1)
    before = _snapshot(store)
    code = main(["import-bag", str(bag), "--out", str(store), "--overwrite",
                 "--camera-topic", "/nope", "--tactile-topic", "/t", "--pose-topic", "/p"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1
    assert err[0].startswith("inhand: error:") and "c.bag" in err[0] and "'/nope'" in err[0]
    assert _snapshot(store) == before
    shutil.rmtree(tmp_path / "c.bag", ignore_errors=True)


def _tf_bag(path, seq):
    """camera + tactile + /tf (world -> tool0) at the camera stamps."""
    with BagWriter(path, ros=2, storage="mcap") as w:
        cam = w.connection(TOPICS["camera_topic"], "sensor_msgs/msg/Image")
        tac = w.connection(TOPICS["tactile_topic"], "sensor_msgs/msg/Image")
        tf = w.connection("/tf", "tf2_msgs/msg/TFMessage")
        T = w.types
        for i, t in enumerate(START + np.round(seq.stamps * 1e9).astype(np.int64)):
            w.write(cam, t, image_message(w, t, seq.camera[i]))
            w.write(tac, t, image_message(w, t, seq.tactile[i]))
            p = pose_stamped(w, t, seq.gripper_poses[i]).pose
            tr = T["geometry_msgs/msg/TransformStamped"](
                header=w.header(t, "world"), child_frame_id="tool0",
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=p.position.x, y=p.position.y, z=0.0),
                    rotation=p.orientation))
            w.write(tf, t, T["tf2_msgs/msg/TFMessage"](transforms=[tr]))
    return path


def test_tf_topic_problems(tmp_path, store):
    seq = _seq()
    bag = _tf_bag(tmp_path / "tf", seq)
    no_frames = load_mapping(None, **{**TOPICS, "pose_topic": "/tf"}, camera_size=(24, 32), tactile_size=(32, 24))
    _fails(bag, store, r"has message type 'tf2_msgs/msg/TFMessage'.*needs --pose-frame parent:child",
           mapping=no_frames)
    wrong = no_frames.model_copy(update={"pose_frame": "world:camera_link"})
    _fails(bag, store, r"pose topic '/tf': no TF chain between 'world' and 'camera_link' "
           r"\(frames: tool0, world\)", mapping=wrong)
    good = no_frames.model_copy(update={"pose_frame": "world:tool0"})
    rep = import_bag(bag, tmp_path / "ok", good)
    got = Dataset.open(tmp_path / "ok").load(rep.sequences[0])
    np.testing.assert_allclose(got.gripper_poses, seq.gripper_poses[::2], atol=1e-9)


def test_gripper_never_closed(tmp_path, store):
    seq = _seq()
    with BagWriter(tmp_path / "open.bag", ros=1) as w:
        conns = [w.connection(TOPICS["camera_topic"], "sensor_msgs/msg/Image"),
                 w.connection(TOPICS["tactile_topic"], "sensor_msgs/msg/Image"),
                 w.connection(TOPICS["pose_topic"], "geometry_msgs/msg/PoseStamped"),
                 w.connection("/gripper/width", "std_msgs/msg/Float64")]
        for i, t in enumerate(START + np.round(seq.stamps * 1e9).astype(np.int64)):
            w.write(conns[0], t, image_message(w, t, seq.camera[i]))
            w.write(conns[1], t, image_message(w, t, seq.tactile[i]))
            w.write(conns[2], t, pose_stamped(w, t, seq.gripper_poses[i]))
            w.write(conns[3], t, w.types["std_msgs/msg/Float64"](data=0.08))
    m = MAP.model_copy(update={"grasp_topic": "/gripper/width"})
    _fails(tmp_path / "open.bag", store, r"grasp topic '/gripper/width': the gripper is never closed", mapping=m)


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    bag = write_sequence_bag(tmp_path / "g.bag", _seq(), ros=1)
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "holiday.jpg").write_bytes(b"precious")
    with pytest.raises(BagImportError, match="not an inhand dataset and not empty"):
        import_bag(bag, mine, MAP, overwrite=True)
    assert (mine / "holiday.jpg").read_bytes() == b"precious"
    with pytest.raises(Exception, match="camera_topic and tactile_topic are both"):
        import_bag(bag, tmp_path / "x", MAP.model_copy(update={"tactile_topic": TOPICS["camera_topic"]}))


def test_bag_time_instead_of_header_stamps(tmp_path):
    """``stamp_source: bag`` ignores broken header stamps (here all equal) and uses receive time."""
    seq = _seq()
    bag = _custom_bag(tmp_path / "h.bag", seq, cam_ns=np.full(20, START))
    with pytest.raises(BagImportError, match="fewer than 2 camera frames|no grasp"):
        import_bag(bag, tmp_path / "a", MAP)  # header stamps all equal: 19 duplicates dropped
    rep = import_bag(bag, tmp_path / "b", MAP.model_copy(update={"stamp_source": "bag"}))
    assert rep.lengths == (10,) and all(" in the bag (" in w for w in rep.warnings)  # calibration defaults only
