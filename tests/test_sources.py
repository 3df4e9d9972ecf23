"""Streaming sources (eval.sources): a bag streamed frame by frame equals the bag imported into
the store, frame for frame and header for header, for ROS 1, ROS 2 sqlite3 and mcap bags with
unequal camera / tactile / pose rates, two grasps and compressed images."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rosbags")

from eval.export import BagWriter  # noqa: E402
from eval.export_sensors import compressed_message, image_message, pose_stamped  # noqa: E402
from eval.importers.mapping import load_mapping  # noqa: E402
from eval.importers.rosbag import BagImportError, import_bag  # noqa: E402
from eval.sequence import Sequence  # noqa: E402
from eval.sources import StoreRecording, as_source, open_recording  # noqa: E402
from eval.sources.bag import BagRecording  # noqa: E402
from eval.store import Dataset  # noqa: E402

TOPICS = dict(camera_topic="/camera/image_raw", tactile_topic="/tactile/image_raw",
              pose_topic="/gripper/pose", grasp_topic="/gripper/closed")
START = 1_700_000_000_000_000_000


def _bag(path, *, ros=2, storage="sqlite3", compressed=False, seconds=3.0, seed=0, tactile_hz=24):
    """Camera 30 Hz, tactile ``tactile_hz`` (offset 7 ms), poses 100 Hz, gripper closed in two
    windows; messages written in time order as a recorder does."""
    rng = np.random.default_rng(seed)
    typ = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    events = [(int(k * 1e9 / 30), "camera") for k in range(int(seconds * 30))]
    events += [(int(7e6 + k * 1e9 / tactile_hz), "tactile") for k in range(int(seconds * tactile_hz))]
    events += [(int(k * 1e7), "pose") for k in range(int(seconds * 100))]
    events += [(int(k * 1e8), "closed") for k in range(int(seconds * 10))]
    with BagWriter(path, ros=ros, storage=storage) as w:
        conns = {"camera": w.connection(TOPICS["camera_topic"], typ),
                 "tactile": w.connection(TOPICS["tactile_topic"], typ),
                 "pose": w.connection(TOPICS["pose_topic"], "geometry_msgs/msg/PoseStamped"),
                 "closed": w.connection(TOPICS["grasp_topic"], "std_msgs/msg/Bool")}
        for rel, role in sorted(events):
            t, s = START + rel, rel * 1e-9
            if role == "pose":
                msg = pose_stamped(w, t, np.array([400 + 20 * s, -150 + 8 * np.sin(2 * s), 0.3 + 0.2 * s]))
            elif role == "closed":
                msg = w.types["std_msgs/msg/Bool"](data=bool(0.2 <= s < 1.3 or 1.6 <= s < 2.8))
            else:
                shape = (80, 120) if role == "camera" else (160, 120)
                frame = rng.integers(0, 256, shape, dtype=np.uint8)
                msg = compressed_message(w, t, frame) if compressed else image_message(w, t, frame)
            w.write(conns[role], t, msg)
    return path


def _same(stream, stored: Sequence) -> int:
    """Compare a streamed grasp with the stored one; returns the frames seen."""
    assert stream.name == stored.name and stream.length == stored.length
    for key in ("stamps", "gripper_poses", "ground_truth", "pregrasp_pose", "pregrasp_cov"):
        np.testing.assert_array_equal(getattr(stream, key), getattr(stored, key), err_msg=key)
    assert json.loads(json.dumps(stream.meta)) == json.loads(json.dumps(stored.meta))
    n = 0
    for fr in stream:
        assert fr.index == n and fr.stamp == float(stored.stamps[n])
        np.testing.assert_array_equal(fr.camera, stored.camera[n])
        np.testing.assert_array_equal(fr.tactile, stored.tactile[n])
        np.testing.assert_array_equal(fr.gripper_pose, stored.gripper_poses[n])
        n += 1
    return n


@pytest.mark.parametrize("ros,storage,compressed", [(1, "sqlite3", False), (2, "sqlite3", True),
                                                    (2, "mcap", False)])
def test_streamed_bag_equals_imported_store(tmp_path, ros, storage, compressed):
    bag = _bag(tmp_path / ("rec.bag" if ros == 1 else "rec"), ros=ros, storage=storage, compressed=compressed)
    mapping = load_mapping(None, **TOPICS)
    report = import_bag(bag, tmp_path / "ds", mapping)
    ds = Dataset.open(tmp_path / "ds")
    rec = BagRecording.open(bag, mapping)
    assert rec.names == ds.names == ["rec_g000", "rec_g001"] and rec.notes == report.warnings
    assert rec.dropped == report.dropped
    for name in ds.names:
        assert rec.length(name) == ds.length(name) > 10
        assert _same(rec.load(name), ds.load(name)) == ds.length(name)
    # each iteration reads the bag again, from frame 0
    again = [fr.camera for fr in rec.load("rec_g001")]
    np.testing.assert_array_equal(np.stack(again), ds.load("rec_g001").camera)


def test_buffer_holds_only_frames_still_needed(tmp_path, monkeypatch):
    """Memory flat in the grasp length: at any time the streaming pass holds a few decoded
    frames (those of steps whose partner frame is still to come), never the grasp."""
    bag = _bag(tmp_path / "long", seconds=3.0)
    rec = BagRecording.open(bag, load_mapping(None, **TOPICS))
    live, peak = set(), [0]
    decode = BagRecording._decode

    def counted(self, role, msg, msgtype, ordinal):
        live.add((role, ordinal))
        peak[0] = max(peak[0], len(live))
        return decode(self, role, msg, msgtype, ordinal)

    monkeypatch.setattr(BagRecording, "_decode", counted)
    name = rec.names[1]
    frames, picks = rec.load(name), rec.grasps[name][1]
    for fr in frames:  # the frames of steps done are released by the source
        live.discard(("camera", picks["camera"][fr.index]))
        live.discard(("tactile", picks["tactile"][fr.index]))
    assert frames.length > 15 and 1 <= peak[0] <= 4


def test_store_recording_and_sequence_sources(tmp_path):
    bag = _bag(tmp_path / "rec", seconds=1.5)
    import_bag(bag, tmp_path / "ds", load_mapping(None, **TOPICS))
    store = open_recording(tmp_path / "ds")
    assert isinstance(store, StoreRecording) and store.split("all") == store.names
    seq = store.dataset.load(store.names[0])
    assert _same(store.load(store.names[0]), seq) == seq.length
    assert _same(as_source(seq), seq) == seq.length
    (tmp_path / "map.yaml").write_text("".join(f"{k}: {v}\n" for k, v in TOPICS.items()))
    streamed = open_recording(bag, mapping=tmp_path / "map.yaml")
    assert isinstance(streamed, BagRecording) and streamed.names == store.names
    with pytest.raises(BagImportError, match="one split 'all'"):
        streamed.split("test")
    with pytest.raises(BagImportError, match="no grasp 'nope'"):
        streamed.load("nope")


def test_bag_without_synchronised_steps_is_refused_before_tracking(tmp_path):
    bag = _bag(tmp_path / "rec", seconds=1.5)
    with pytest.raises(BagImportError, match="no grasp has two or more synchronised steps"):
        BagRecording.open(bag, load_mapping(None, **TOPICS, sync_tolerance_s=1e-6))


def test_a_tactile_frame_shared_by_steps_is_handed_on_as_a_copy(tmp_path):
    """Tactile at 10 Hz under a 15 Hz camera: several steps take the same tactile message (as
    the import does, within a 70 ms tolerance); each step gets its own array, as from the store."""
    bag = _bag(tmp_path / "slow", seconds=2.0, tactile_hz=10)
    mapping = load_mapping(None, **TOPICS, sync_tolerance_s=0.07)
    import_bag(bag, tmp_path / "ds", mapping)
    ds, rec = Dataset.open(tmp_path / "ds"), BagRecording.open(bag, mapping)
    name = ds.names[0]
    picks = rec.grasps[name][1]["tactile"]
    assert len(set(picks)) < len(picks)  # shared messages
    assert _same(rec.load(name), ds.load(name)) == ds.length(name)
    frames = list(rec.load(name))
    for a, b in zip(frames, frames[1:]):
        assert not np.shares_memory(a.tactile, b.tactile)
