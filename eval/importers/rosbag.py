"""Import ROS 1 ``.bag`` and ROS 2 bags (sqlite3, mcap) into the sequence store.

Reading goes through ``rosbags.highlevel.AnyReader`` (the optional extra ``inhand[ros]``,
imported lazily). The camera stream is the reference clock: per grasp its frames are resampled
to the target rate (``common.preprocess.resample_indices``; the paper records at 30 Hz and
uses 15 Hz, Sec. IV-B), the tactile frame and the gripper pose nearest in time (within the
sync tolerance; poses interpolated between their neighbours) are attached, images are made
gray and resized by ``common.preprocess``, and ground truth is the paper's formula
``fusion.frames.pose_changes`` (Eq. 6). ROS positions are metres; everything inside is mm.

Decoding lives in :mod:`~eval.importers.rosbag_decode`, collectors in :mod:`~eval.importers.rosbag_streams`, sync in :mod:`~eval.importers.rosbag_sync`
and TF chains in :mod:`~eval.importers.rosbag_tf`; this module owns the bag reading and the atomic
write: the store is built in a temporary directory beside the target and renamed at the end, so
a failed import leaves the target untouched.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eval.errors import EvalError
from eval.importers.mapping import BagMapping
from eval.importers import rosbag_streams as rs
from eval.importers.rosbag_defaults import missing_calibration, wanted
from eval.importers.rosbag_sync import synchronise
from eval.importers.rosbag_tf import ChainError
from eval.sequence import Sequence


class BagImportError(EvalError):
    """A bag cannot be imported; the message names the bag, the topic and the problem."""


IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry", rs.TF_TYPE)
GRASP_TYPES = ("std_msgs/msg/Bool", "sensor_msgs/msg/JointState", "std_msgs/msg/Float32",
               "std_msgs/msg/Float64")


@dataclass
class BagStreams:
    """Raw streams of one bag. Stamps are int64 ns; poses (N, 3) mm/mm/rad; images resized."""

    bag: Path
    start_ns: int
    camera: rs.ImageStream
    tactile: rs.ImageStream
    pose_ns: np.ndarray
    poses: np.ndarray
    grasps_ns: list[tuple[int, int]] | None
    notes: list[str] = field(default_factory=list)
    #: intrinsics (3, 3) of the first CameraInfo message and the (H, W) they belong to
    camera_k: tuple[np.ndarray, tuple[int, int]] | None = None
    #: pre-grasp estimates from the mapping's pregrasp_topic
    pregrasp: Any = None
    #: planar-convention calibration ``role -> (K (3, 3), (H, W))`` (camera_plane, tactile_info)
    planar: dict = field(default_factory=dict)
    #: the mapping with frame sizes resolved from the bag's CameraInfo
    mapping: Any = None


@dataclass(frozen=True)
class ImportReport:
    """What an import wrote: sequence names and lengths, frames dropped, warnings."""

    out: Path
    sequences: tuple[str, ...]
    lengths: tuple[int, ...]
    dropped: int
    warnings: tuple[str, ...]


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:  # pragma: no cover - depends on the environment
        raise BagImportError("reading bags needs the optional extra: pip install 'inhand[ros]'") from None
    return AnyReader


def _reader_paths(bag: Path) -> list[Path]:
    if not bag.exists():
        raise BagImportError(f"{bag}: no such bag file or directory")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise BagImportError(f"{bag}: a ROS 2 bag directory must hold metadata.yaml")
    if bag.is_file() and bag.suffix != ".bag":
        raise BagImportError(f"{bag}: expected a ROS 1 '.bag' file or a ROS 2 bag directory")
    return [bag]


def _connections(reader: Any, bag: Path, topic: str, allowed: tuple[str, ...], role: str) -> list:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        have = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise BagImportError(f"{bag}: {role} topic {topic!r} not in the bag (topics: {have})")
    bad = sorted({c.msgtype for c in conns} - set(allowed))
    if bad:
        hint = " (a TF topic needs --pose-frame parent:child)" if bad[0] == rs.TF_TYPE else ""
        raise BagImportError(f"{bag}: {role} topic {topic!r} has message type {bad[0]!r}, "
                             f"expected one of {', '.join(allowed)}{hint}")
    return conns


INFO_ROLES = {"camera_info": "camera_info_topic", "camera_plane": "camera_plane_topic",
              "tactile_info": "tactile_info_topic"}
EXTRA_ROLES = {"finger_rects": ("finger_rects_topic", "sensor_msgs/msg/RegionOfInterest"),
               "markers": ("markers_topic", "std_msgs/msg/Bool"),
               "camera_calibration": ("camera_calibration_topic", "std_msgs/msg/String"),
               "tactile_calibration": ("tactile_calibration_topic", "std_msgs/msg/String")}


def _read_infos(reader: Any, bag: Path, m: BagMapping, progress: bool) -> dict[str, rs.CameraInfoCollector]:
    """The CameraInfo topics first (a few messages): they fix the frame sizes."""
    infos = {role: rs.CameraInfoCollector() for role, key in INFO_ROLES.items() if wanted(reader, m, key)}
    conns = {}
    for role, col in infos.items():
        topic = getattr(m, INFO_ROLES[role])
        for c in _connections(reader, bag, topic, ("sensor_msgs/msg/CameraInfo",), role):
            conns[id(c)] = (f"{role} topic {topic!r}", col)
    for role, (key, typ) in EXTRA_ROLES.items():
        if wanted(reader, m, key):
            infos[role] = rs.ListCollector()
            for c in _connections(reader, bag, getattr(m, key), (typ,), role):
                conns[id(c)] = (f"{role} topic {getattr(m, key)!r}", infos[role])
    if conns:  # (no connections would mean "every message" to the reader)
        _read_messages(reader, bag, conns, progress)
    for role, col in infos.items():
        if role not in EXTRA_ROLES and col.k is None:
            raise BagImportError(f"{bag}: {role} topic {getattr(m, INFO_ROLES[role])!r}: no messages")
    return infos


def _sizes(m: BagMapping, infos: dict) -> BagMapping:
    """``m`` with camera / tactile sizes from the planar CameraInfo where the mapping gives none."""
    update = {}
    # only the planar-convention topics (what this project's sensor bags carry) fix the sizes:
    # a rig's ordinary CameraInfo keeps the importer's default output size
    for key, roles in (("camera_size", ("camera_plane",)), ("tactile_size", ("tactile_info",))):
        sizes = [infos[r].size for r in roles if r in infos and min(infos[r].size) > 0]
        if key not in m.model_fields_set and sizes:
            update[key] = tuple(sizes[0])
    return m.model_copy(update=update) if update else m


def _collectors(reader: Any, bag: Path, m: BagMapping, images: type = rs.ImageCollector
                ) -> dict[int, tuple[str, rs.Collector]]:
    """Connection id -> (role, collector) for every stream the mapping names."""
    pose_types = POSE_TYPES if m.tf_frames else POSE_TYPES[:-1]
    roles: list[tuple[str, str, tuple[str, ...], rs.Collector]] = [
        ("camera", m.camera_topic, IMAGE_TYPES,
         images(size=m.camera_size, channels=1, stamp_source=m.stamp_source)),
        ("tactile", m.tactile_topic, IMAGE_TYPES,
         images(size=m.tactile_size, channels=m.tactile_channels, stamp_source=m.stamp_source)),
        ("pose", m.pose_topic, pose_types, rs.PoseCollector(stamp_source=m.stamp_source)),
    ]
    pose_given = m.pregrasp_pose and "pregrasp_topic" not in m.model_fields_set  # the mapping's wins
    if m.pregrasp_topic and wanted(reader, m, "pregrasp_topic") and not pose_given:
        roles.append(("pregrasp", m.pregrasp_topic, POSE_TYPES[:2], rs.PregraspCollector()))
    if m.grasp_topic:
        roles.append(("grasp", m.grasp_topic, GRASP_TYPES,
                      rs.GraspCollector(width_m=m.grasp_width_m, joints=m.grasp_joints)))
    out: dict[int, tuple[str, rs.Collector]] = {}
    for role, topic, allowed, collector in roles:
        for c in _connections(reader, bag, topic, allowed, role):
            out[id(c)] = (f"{role} topic {topic!r}", collector)
    if m.tf_frames:  # static transforms complete the chain when the bag has them
        pose_collector = roles[2][3]
        for c in reader.connections:
            if c.topic == "/tf_static" and c.msgtype == rs.TF_TYPE and id(c) not in out:
                out[id(c)] = ("topic '/tf_static'", rs.StaticTF(pose_collector))
    return out


def _read_messages(reader: Any, bag: Path, collectors: dict, progress: bool) -> None:
    from tqdm import tqdm

    conns = [c for c in reader.connections if id(c) in collectors]
    total = sum(c.msgcount for c in conns)
    where = "bag header"
    try:
        for conn, t_ns, raw in tqdm(reader.messages(connections=conns), total=total,
                                    desc=f"reading {bag.name}", unit="msg", disable=not progress):
            where, collector = collectors[id(conn)]
            collector.add(reader.deserialize(raw, conn.msgtype), conn.msgtype, int(t_ns))
    except rs.StreamError as exc:
        raise BagImportError(f"{bag}: {where}: {exc}") from None
    except _read_errors() as exc:
        raise BagImportError(f"{bag}: corrupt or truncated bag while reading {where} "
                             f"({type(exc).__name__}: {exc})") from None


def _read_errors() -> tuple[type[BaseException], ...]:
    """What rosbags, sqlite3, mcap, struct and the decompressors raise on damaged bytes (a bug
    of ours, e.g. a TypeError, keeps its traceback)."""
    import sqlite3
    import struct

    from rosbags.highlevel.anyreader import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, struct.error, sqlite3.Error,
            EOFError, OSError, ValueError, IndexError, KeyError, RuntimeError)


def read_bag(bag: Path | str, mapping: BagMapping, *, progress: bool = False,
             images: type = rs.ImageCollector) -> BagStreams:
    """Read the streams ``mapping`` names from ``bag`` (ROS 1 file or ROS 2 directory);
    ``images``: the image collector class (:mod:`eval.sources.bag` keeps stamps only)."""
    bag = Path(bag)
    mapping.require_topics(where=str(bag))
    AnyReader = _rosbags()
    paths = _reader_paths(bag)
    try:
        reader = AnyReader(paths)
        reader.open()
    except Exception as exc:
        raise BagImportError(f"{bag}: cannot open bag, corrupt or truncated "
                             f"({type(exc).__name__}: {exc})") from None
    try:
        infos = _read_infos(reader, bag, mapping, progress)
        mapping = _sizes(mapping, infos)
        notes = missing_calibration(reader, bag, mapping)
        collectors = _collectors(reader, bag, mapping, images)
        start_ns = int(reader.start_time)
        _prepass_grasps(reader, bag, collectors, mapping, start_ns, progress)
        rest = {k: v for k, v in collectors.items() if not v[0].startswith("grasp ")}
        _read_messages(reader, bag, rest, progress)
    finally:
        reader.close()
    streams = _finish_streams(bag, start_ns, collectors, mapping, infos)
    streams.notes[:0] = notes
    return streams


#: images further than this (bag receive time) from every grasp window are not decoded or kept
WINDOW_MARGIN_NS = 2_000_000_000


def _prepass_grasps(reader: Any, bag: Path, collectors: dict, m: BagMapping, start_ns: int,
                    progress: bool) -> None:
    """Find the grasp windows first (a small topic) so that images outside them are skipped."""
    grasp = {k: v for k, v in collectors.items() if v[0].startswith("grasp ")}
    if grasp:
        _read_messages(reader, bag, grasp, progress)
    windows = _grasp_windows(bag, start_ns, {"grasp": next(iter(grasp.values()))} if grasp else {}, m)
    if windows:
        for _, col in collectors.values():
            if isinstance(col, rs.ImageCollector):
                col.keep_only(windows, margin_ns=WINDOW_MARGIN_NS)


def _finish_streams(bag: Path, start_ns: int, collectors: dict, m: BagMapping,
                    infos: dict | None = None) -> BagStreams:
    by_role = {where.split(" ")[0]: (where, c) for where, c in collectors.values()
               if where != "topic '/tf_static'"}
    notes: list[str] = []
    streams = {}
    for role in ("camera", "tactile"):
        where, col = by_role[role]
        streams[role], more = col.finish()
        notes += [f"{bag}: {where}: {n}" for n in more]
        if len(streams[role].stamps_ns) == 0:
            raise BagImportError(f"{bag}: {where}: no messages")
    where, pose_col = by_role["pose"]
    try:
        pose_ns, poses, more = pose_col.finish(frames=m.tf_frames, tolerance_s=m.sync_tolerance_s)
    except (rs.StreamError, ChainError) as exc:
        raise BagImportError(f"{bag}: {where}: {exc}") from None
    notes += [f"{bag}: {where}: {n}" for n in more]
    if len(pose_ns) == 0:
        raise BagImportError(f"{bag}: {where}: no gripper poses")
    grasps = _grasp_windows(bag, start_ns, by_role, m)
    infos = infos or {}

    def sized(role: str, stream: str):  # K belongs to the CameraInfo's own size (the image's at 0 x 0)
        col = infos[role]
        return col.k, col.size if min(col.size) > 0 else streams[stream].raw_shape[:2]

    info = sized("camera_info", "camera") if "camera_info" in infos else None
    planar = {r: sized(r, "camera" if r == "camera_plane" else "tactile")
              for r in ("camera_plane", "tactile_info") if r in infos}
    if "finger_rects" in infos:  # boxes of the first grasp, at the recorded frame size
        planar["finger_rects"] = ([[r.x_offset, r.y_offset, r.x_offset + r.width, r.y_offset + r.height]
                                   for r in infos["finger_rects"].first()], streams["camera"].raw_shape[:2])
    if "markers" in infos and infos["markers"].first():
        planar["markers"] = bool(infos["markers"].first()[0].data)
    for role in ("camera_calibration", "tactile_calibration"):
        if role in infos and infos[role].first():
            planar[role] = str(infos[role].first()[0].data)
    pregrasp = by_role["pregrasp"][1] if "pregrasp" in by_role else None
    return BagStreams(bag, start_ns, streams["camera"], streams["tactile"], pose_ns, poses,
                      grasps, notes, camera_k=info, pregrasp=pregrasp, planar=planar, mapping=m)


def _grasp_windows(bag: Path, start_ns: int, by_role: dict, m: BagMapping
                   ) -> list[tuple[int, int]] | None:
    if m.grasps:
        return [(start_ns + int(round(t0 * 1e9)), start_ns + int(round(t1 * 1e9)))
                for t0, t1 in m.grasps]
    if "grasp" not in by_role:
        return None
    where, col = by_role["grasp"]
    windows = col.finish(min_s=m.min_grasp_s)
    if not windows:
        raise BagImportError(f"{bag}: {where}: the gripper is never closed for "
                             f"{m.min_grasp_s} s or longer (no grasp found)")
    return windows


def build_sequences(streams: BagStreams, mapping: BagMapping, *, name: str,
                    make: Any = rs.make_sequence) -> tuple[list[Sequence], int, list[str]]:
    """Cut, synchronise and resample ``streams`` into one :class:`Sequence` per grasp.

    Returns the sequences, the number of camera steps dropped for want of a tactile frame or a
    pose within the tolerance, and warnings (one line each).
    """
    mapping = streams.mapping or mapping  # frame sizes resolved from the bag's CameraInfo
    cam = streams.camera
    windows = streams.grasps_ns or [(int(cam.stamps_ns[0]), int(cam.stamps_ns[-1]))]
    seqs, dropped, notes = [], 0, list(streams.notes)
    for k, (t0, t1) in enumerate(windows):
        steps, lost, more = synchronise(streams, t0_ns=t0, t1_ns=t1, mapping=mapping)
        dropped += lost
        notes += [f"{streams.bag}: grasp {k}: {n}" for n in more]
        if steps is None:
            continue
        pre = None
        if streams.pregrasp is not None:
            pre = streams.pregrasp.before(int(steps["stamps_ns"][0]) + int(mapping.sync_tolerance_s * 1e9))
            if pre is None:
                notes.append(f"{streams.bag}: grasp {k}: no pre-grasp pose on {mapping.pregrasp_topic!r} "
                             f"before contact; using the {'mapping' if mapping.pregrasp_pose else 'gripper'} pose")
        seqs.append(make(f"{name}_g{k:03d}", steps, streams, mapping,
                         grasp=k, window_ns=(t0, t1), pregrasp_msg=pre))
    return seqs, dropped, notes


def _safe_name(bag: Path) -> str:
    stem = bag.name[:-4] if bag.name.endswith(".bag") else bag.name
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in stem) or "bag"


def import_bag(bag: Path | str, out: Path | str, mapping: BagMapping, *, overwrite: bool = False,
               progress: bool = False) -> ImportReport:
    """Import ``bag`` into a new dataset at ``out``; on any error ``out`` is left as it was."""
    from common.atomic import clean_stale

    bag, out = Path(bag), Path(out)
    clean_stale(out)  # a killed run's leftovers go even when this run is refused
    if out.exists() and not overwrite:
        raise BagImportError(f"{out}: output exists (give --overwrite to replace it)")
    if out.exists() and not (out / "manifest.json").is_file() and any(Path(out).iterdir()):
        raise BagImportError(f"{out}: not an inhand dataset and not empty; refusing to replace it")
    streams = read_bag(bag, mapping, progress=progress)
    seqs, dropped, notes = build_sequences(streams, mapping, name=_safe_name(bag))
    mapping = streams.mapping or mapping
    if not seqs:
        raise BagImportError(f"{bag}: no grasp has two or more synchronised steps "
                             f"({'; '.join(notes[-3:]) or 'no frames'})")
    _write_store(out, seqs, attrs={"source": "bag", "bag": str(bag), "warnings": notes,
                                   "mapping": mapping.model_dump(mode="json")})
    return ImportReport(out, tuple(s.name for s in seqs), tuple(s.length for s in seqs),
                        dropped, tuple(notes))


def _write_store(out: Path, seqs: list[Sequence], *, attrs: dict[str, Any]) -> None:
    """Build the dataset in a temporary directory beside ``out`` and swap it in whole
    (:func:`common.atomic.staged_dir`; leftovers of a killed run are removed first)."""
    from common.atomic import staged_dir
    from eval.store import Dataset

    with staged_dir(out) as tmp:
        ds = Dataset.create(tmp, attrs=attrs)
        for seq in seqs:
            ds.add(seq)
        ds.set_splits({"all": [s.name for s in seqs]})
