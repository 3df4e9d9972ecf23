"""Pure helpers of the bag importer: stream cleaning, collectors, TF chains, sensor metadata.

Message decoding lives in :mod:`eval.importers.rosbag_decode`.

Nothing here opens a file: collectors receive deserialised ``rosbags`` messages one by one
and :func:`make_sequence` turns synchronised steps (:mod:`eval.importers.rosbag_sync`) into a Sequence.
Problems raise :class:`StreamError` (the importer adds bag and topic to the message).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from eval.importers.rosbag_decode import StreamError, decode_frame
from eval.importers.rosbag_tf import tf_chain, yaw_from_quaternion
from eval.sequence import Sequence
from fusion.frames import pose_changes

TF_TYPE = "tf2_msgs/msg/TFMessage"


class Collector(Protocol):
    def add(self, msg: Any, msgtype: str, t_ns: int) -> None: ...


def stamp_ns(msg: Any, t_ns: int, source: str) -> int:
    """Header stamp in ns (bag time when ``source='bag'``, absent or zero)."""
    header = getattr(msg, "header", None)
    if source == "header" and header is not None:
        ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        if ns > 0:
            return ns
    return int(t_ns)


@dataclass(frozen=True)
class ImageStream:
    """stamps_ns (N,) int64 increasing; frames (N, H, W[, C]) uint8 at the output size."""

    stamps_ns: np.ndarray
    frames: np.ndarray
    raw_shape: tuple[int, ...]


def clean_order(stamps_ns: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Indices that sort ``stamps_ns`` and drop repeated stamps (first kept), with notes."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    notes = []
    late = int(np.sum(stamps_ns[1:] < np.maximum.accumulate(stamps_ns)[:-1])) if stamps_ns.size else 0
    if late:
        notes.append(f"{late} message(s) out of order by stamp (sorted)")
    order = np.argsort(stamps_ns, kind="stable")
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = np.diff(stamps_ns[order]) > 0
    if not keep.all():
        notes.append(f"{int((~keep).sum())} message(s) with a duplicate stamp dropped")
    return order[keep], notes


class ImageCollector:
    """Decodes, converts (gray or RGB) and resizes each image as it arrives (bounded memory)."""

    def __init__(self, *, size: tuple[int, int], channels: int, stamp_source: str):
        self.size, self.channels, self.stamp_source = tuple(size), channels, stamp_source
        self.stamps: list[int] = []
        self.frames: list[np.ndarray] = []
        self.raw_shape: tuple[int, ...] | None = None
        self.windows: np.ndarray | None = None

    def keep_only(self, windows_ns: list[tuple[int, int]], *, margin_ns: int) -> None:
        """Skip messages received further than ``margin_ns`` from every ``(t0, t1)`` window."""
        self.windows = np.asarray(windows_ns, np.int64).reshape(-1, 2) + np.array([-margin_ns, margin_ns])

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        if self.windows is not None and not np.any((self.windows[:, 0] <= t_ns) & (t_ns <= self.windows[:, 1])):
            return
        frame, shape = decode_frame(msg, msgtype, size=self.size, channels=self.channels)
        if self.raw_shape is None:
            self.raw_shape = shape
        elif shape[:2] != self.raw_shape[:2]:
            raise StreamError(f"message {len(self.frames)} is {shape[0]}x{shape[1]} px, "
                              f"earlier ones {self.raw_shape[0]}x{self.raw_shape[1]}")
        self._bytes = getattr(self, "_bytes", 0) + frame.nbytes
        from common.bounds import exceeded

        too_much = exceeded("max_stream_bytes", float(self._bytes), field=f"image stream at message {len(self.frames)}")
        if too_much:
            raise StreamError(too_much)
        self.frames.append(frame)
        self.stamps.append(stamp_ns(msg, t_ns, self.stamp_source))

    def finish(self) -> tuple[ImageStream, list[str]]:
        if not self.frames:
            return ImageStream(np.zeros(0, np.int64), np.zeros((0, *self.size), np.uint8), ()), []
        idx, notes = clean_order(np.asarray(self.stamps, np.int64))
        stream = ImageStream(np.asarray(self.stamps, np.int64)[idx],
                             np.stack(self.frames)[idx], tuple(self.raw_shape or ()))
        return stream, notes


def _pose_of(msg: Any, msgtype: str) -> tuple[Any, Any]:
    """(position, orientation) of the supported single-pose messages."""
    if msgtype.endswith("TransformStamped"):
        return msg.transform.translation, msg.transform.rotation
    pose = msg.pose.pose if msgtype.endswith(("PoseWithCovarianceStamped", "Odometry")) else msg.pose
    return pose.position, pose.orientation


class PoseCollector:
    """Gripper poses from pose messages or a TF chain; planar (x mm, y mm, yaw rad)."""

    def __init__(self, *, stamp_source: str):
        self.stamp_source = stamp_source
        self.samples: list[tuple[int, float, float, float]] = []
        self.edges: dict[tuple[str, str], list[tuple[int, tuple, tuple]]] = {}
        self.static: set[tuple[str, str]] = set()

    def add(self, msg: Any, msgtype: str, t_ns: int, *, static: bool = False) -> None:
        if msgtype == TF_TYPE:
            for tr in msg.transforms:
                key = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                tv, rv = tr.transform.translation, tr.transform.rotation
                self.edges.setdefault(key, []).append(
                    (stamp_ns(tr, t_ns, "header"), (tv.x, tv.y, tv.z), (rv.x, rv.y, rv.z, rv.w)))
                if static:
                    self.static.add(key)
            return
        p, q = _pose_of(msg, msgtype)
        yaw = float(yaw_from_quaternion(q.x, q.y, q.z, q.w))
        self.samples.append((stamp_ns(msg, t_ns, self.stamp_source), p.x * 1e3, p.y * 1e3, yaw))

    def finish(self, *, frames: tuple[str, str] | None, tolerance_s: float
               ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        if frames is not None and self.edges:
            return tf_chain(self.edges, self.static, frames, tolerance_s)
        if frames is not None and not self.samples:
            raise StreamError(f"no transforms for the chain {frames[0]} -> {frames[1]}")
        arr = np.asarray(self.samples, dtype=np.float64).reshape(-1, 4)
        ns = np.asarray([s[0] for s in self.samples], dtype=np.int64)
        idx, notes = clean_order(ns)
        return ns[idx], arr[idx, 1:], notes


class StaticTF:
    """Feeds ``/tf_static`` messages into a :class:`PoseCollector` as static edges."""

    def __init__(self, poses: PoseCollector):
        self.poses = poses

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        self.poses.add(msg, msgtype, t_ns, static=True)


class GraspCollector:
    """Gripper state: Bool (true = grasped) or a width (JointState, Float*) below a threshold."""

    def __init__(self, *, width_m: float, joints: tuple[str, ...]):
        self.width_m, self.joints = width_m, tuple(joints)
        self.states: list[tuple[int, bool]] = []

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        if msgtype.endswith("Bool"):
            closed = bool(msg.data)
        elif msgtype.endswith("JointState"):
            names, pos = list(msg.name), np.asarray(msg.position, float)
            missing = [j for j in self.joints if j not in names]
            if missing or pos.size == 0:
                raise StreamError(f"JointState lacks joint(s) {missing or 'positions'} (has {names})")
            width = sum(pos[names.index(j)] for j in self.joints) if self.joints else pos[0]
            closed = bool(width < self.width_m)
        else:
            closed = bool(float(msg.data) < self.width_m)
        self.states.append((stamp_ns(msg, t_ns, "header"), closed))

    def finish(self, *, min_s: float) -> list[tuple[int, int]]:
        """Windows (first, last closed stamp in ns) of runs of at least ``min_s`` seconds."""
        windows, start, last = [], None, None
        for ns, closed in sorted(self.states):
            if closed:
                start, last = (ns if start is None else start), ns
            elif start is not None:
                windows.append((start, last))
                start = None
        if start is not None:
            windows.append((start, last))
        return [(a, b) for a, b in windows if (b - a) * 1e-9 >= min_s]


class PregraspCollector:
    """Pre-grasp object poses (mm, rad) with their tangent covariance (mm^2, rad^2) or None."""

    def __init__(self) -> None:
        self.items: list[tuple[int, np.ndarray, np.ndarray | None]] = []

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        from eval.export import planar_covariance

        p, q = _pose_of(msg, msgtype)
        pose = np.array([p.x * 1e3, p.y * 1e3, float(yaw_from_quaternion(q.x, q.y, q.z, q.w))])
        cov = None
        if msgtype.endswith("PoseWithCovarianceStamped"):
            cov = planar_covariance(np.asarray(msg.pose.covariance, np.float64), pose[2])
            try:
                np.linalg.cholesky(0.5 * (cov + cov.T))
            except np.linalg.LinAlgError:
                cov = None  # unknown (zeros) or broken: the mapping's sigma is used instead
        self.items.append((stamp_ns(msg, t_ns, "header"), pose, cov))

    def before(self, t_ns: int) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The latest estimate stamped at or before ``t_ns``, or None."""
        earlier = [it for it in self.items if it[0] <= t_ns]
        if not earlier:
            return None
        _, pose, cov = max(earlier, key=lambda it: it[0])
        return pose, cov


class ListCollector:
    """Messages of a small topic; :meth:`first` gives those stamped like the first one (within
    1 us: a list written at one moment, e.g. one grasp's finger boxes)."""

    def __init__(self) -> None:
        self.items: list[tuple[int, Any]] = []

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        self.items.append((int(t_ns), msg))

    def first(self) -> list[Any]:
        if not self.items:
            return []
        t0 = min(t for t, _ in self.items)
        return [m for t, m in self.items if t - t0 < 1000]


class CameraInfoCollector:
    """Keeps the intrinsic matrix ``K`` (3, 3) of the first ``sensor_msgs/CameraInfo``."""

    def __init__(self) -> None:
        self.k: np.ndarray | None = None
        self.size: tuple[int, int] | None = None

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        if self.k is None:
            k = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, np.float64)
            if k.shape != (9,) or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
                raise StreamError(f"CameraInfo K must hold 9 finite values with fx, fy > 0, got {k.tolist()}")
            self.k, self.size = k.reshape(3, 3), (int(msg.height), int(msg.width))


def camera_from_info(k: np.ndarray, raw_hw: tuple[int, int], out_hw: tuple[int, int],
                     plane_mm: float | None) -> dict[str, Any]:
    """Camera section of ``meta["sensor"]`` from intrinsics ``k`` at the recorded size ``raw_hw``.

    Scaled to ``out_hw``; with the contact-plane distance Z, ``hand (x, y) = Z (u - cx) / fx,
    Z (v - cy) / fy`` (pinhole, image axes along the hand axes).
    """
    sy, sx = out_hw[0] / raw_hw[0], out_hw[1] / raw_hw[1]
    # pixel centres: u' = (u + 0.5) s - 0.5
    fx, fy = k[0, 0] * sx, k[1, 1] * sy
    cx, cy = (k[0, 2] + 0.5) * sx - 0.5, (k[1, 2] + 0.5) * sy - 0.5
    cam: dict[str, Any] = {"height": int(out_hw[0]), "width": int(out_hw[1]),
                           "fx": fx, "fy": fy, "cx": cx, "cy": cy, "finger_rects": []}
    if plane_mm is not None:
        cam["plane_distance_mm"] = float(plane_mm)
        cam["hand_from_image"] = [[plane_mm / fx, 0.0, -plane_mm * cx / fx],
                                  [0.0, plane_mm / fy, -plane_mm * cy / fy]]
    return cam


def planar_section(k: np.ndarray, info_hw: tuple[int, int], out_hw: tuple[int, int]) -> dict[str, Any]:
    """``hand_from_image`` and mm per pixel per axis at ``out_hw`` from a CameraInfo ``K`` in
    the planar convention (``eval.export_sensors``: ``u = x / sx + cx``) at ``info_hw``."""
    fy_s, fx_s = out_hw[0] / info_hw[0], out_hw[1] / info_hw[1]
    sx, sy = 1.0 / (k[0, 0] * fx_s), 1.0 / (k[1, 1] * fy_s)
    cx, cy = (k[0, 2] + 0.5) * fx_s - 0.5, (k[1, 2] + 0.5) * fy_s - 0.5
    return {"hand_from_image": [[sx, 0.0, -sx * cx], [0.0, sy, -sy * cy]], "mm_per_px_xy": [sx, sy]}


def sensor_meta(mapping: Any, camera_hw: tuple[int, ...], tactile_hw: tuple[int, ...],
                camera_k: tuple[np.ndarray, tuple[int, int]] | None = None,
                planar: dict | None = None) -> dict:
    """``meta["sensor"]``: the mapping's sections, else the folder importer's default geometry."""
    from eval.importers.folder import FolderOptions, sensor_meta as folder_sensor

    opts = FolderOptions(camera_size=tuple(mapping.camera_size), tactile_size=tuple(mapping.tactile_size),
                         fit=False,  # bag frames are resized to the mapping's sizes exactly
                         tactile_channels=mapping.tactile_channels,
                         camera_mm_per_px=mapping.camera_mm_per_px,
                         tactile_mm_per_px=mapping.tactile_mm_per_px)
    sensor = folder_sensor(opts, tuple(camera_hw), tuple(tactile_hw))
    if camera_k is not None:  # calibrated intrinsics replace the default camera geometry
        default = sensor["camera"]
        sensor["camera"] = camera_from_info(camera_k[0], tuple(camera_k[1]), tuple(mapping.camera_size),
                                            mapping.plane_distance_mm)
        sensor["camera"].setdefault("hand_from_image", default["hand_from_image"])
        sensor["camera"].setdefault("plane_distance_mm", default["plane_distance_mm"])
    planar = planar or {}
    if "tactile_info" in planar:  # the tactile sensor's own calibration replaces the default
        k, hw = planar["tactile_info"]
        sec = planar_section(k, tuple(hw), tuple(mapping.tactile_size))
        sensor["tactile"].update(sec, mm_per_px=sec["mm_per_px_xy"][0])
    if "camera_plane" in planar:
        k, hw = planar["camera_plane"]
        sensor["camera"].update(planar_section(k, tuple(hw), tuple(mapping.camera_size)))
        if camera_k is not None and mapping.plane_distance_mm is None:  # Z = fx * (mm per px)
            sensor["camera"]["plane_distance_mm"] = float(sensor["camera"]["fx"] * sensor["camera"]["mm_per_px_xy"][0])
    if "finger_rects" in planar:
        rects, (hi, wi) = planar["finger_rects"]
        sv, su = mapping.camera_size[0] / hi, mapping.camera_size[1] / wi
        sensor["camera"]["finger_rects"] = [[r[0] * su, r[1] * sv, r[2] * su, r[3] * sv] for r in rects]
    if "markers" in planar:
        sensor["tactile"]["markers"] = planar["markers"]
    for name in ("camera", "tactile"):
        if f"{name}_calibration" in planar:
            sensor[name]["covariance_calibration"] = planar[f"{name}_calibration"]
    sensor.update({k: dict(v) if isinstance(v, dict) else v for k, v in mapping.sensor.items()})
    return sensor


def make_sequence(name: str, steps: dict[str, np.ndarray], streams: Any, mapping: Any, *,
                  grasp: int, window_ns: tuple[int, int],
                  pregrasp_msg: tuple[np.ndarray, np.ndarray | None] | None = None) -> Sequence:
    """One grasp as a :class:`Sequence`; ground truth by the paper's formula (Eq. 6)."""
    grippers = np.asarray(steps["poses"], np.float64)
    pregrasp = np.asarray(mapping.pregrasp_pose if mapping.pregrasp_pose else grippers[0], float)
    pre_cov = np.diag(np.square(mapping.pregrasp_sigma))
    if pregrasp_msg is not None:
        pregrasp = pregrasp_msg[0]
        pre_cov = pre_cov if pregrasp_msg[1] is None else 0.5 * (pregrasp_msg[1] + pregrasp_msg[1].T)
    sensor = sensor_meta(mapping, streams.camera.raw_shape[:2], streams.tactile.raw_shape[:2],
                         getattr(streams, "camera_k", None), getattr(streams, "planar", None))
    meta = {"object": mapping.object, "known": mapping.known, "motion": mapping.motion,
            "source": "bag", "rate_hz": mapping.rate_hz, "sensor": sensor,
            "stamp_offset_ns": int(streams.start_ns),
            "generator": {"bag": str(streams.bag), "grasp": grasp, "window_ns": list(window_ns),
                          "camera_raw_shape": list(streams.camera.raw_shape),
                          "tactile_raw_shape": list(streams.tactile.raw_shape)}}
    # stamps are seconds from the bag's first message (full float64 precision); the absolute
    # start is kept in meta so exports can restore ROS time
    stamps = (steps["stamps_ns"] - streams.start_ns).astype(np.float64) * 1e-9
    return Sequence(name=name, stamps=stamps,
                    camera=steps["camera"], tactile=steps["tactile"], gripper_poses=grippers,
                    ground_truth=pose_changes(grippers), pregrasp_pose=pregrasp,
                    pregrasp_cov=pre_cov, meta=meta)
