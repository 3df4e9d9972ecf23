"""Sensor bags from sequences: camera and tactile images, gripper poses, gripper state, the
pre-grasp pose estimate and the sensor calibration, as a real rig would record them.

Calibration travels as ``sensor_msgs/CameraInfo`` (one message per grasp, 1 ms before its
first frame, at the frames' size):

- ``/camera/camera_info``: the camera's pinhole intrinsics ``K`` (fx, fy, cx, cy in pixels).
- ``/camera/plane_info`` and ``/tactile/camera_info``: the *planar convention* of this project
  for a sensor that looks at the contact plane: ``K = [[1/sx, 0, cx], [0, 1/sy, cy], [0, 0, 1]]``
  with ``sx``, ``sy`` the mm per pixel along u and v, so ``u = x / sx + cx``, ``v = y / sy + cy``
  for a hand-plane point ``(x, y)`` in mm (``hand_from_image`` inverted). ``distortion_model``
  is ``"planar"``; ``D`` is empty. The camera's contact-plane distance is ``fx * sx``.
- ``/camera/finger_rects``: one ``sensor_msgs/RegionOfInterest`` per static finger box of the
  camera (``x_offset, y_offset, width, height`` in pixels of the frames).
- ``/tactile/markers``: ``std_msgs/Bool``, whether the gel carries markers.
- ``/camera/covariance_calibration`` and ``/tactile/covariance_calibration``: ``std_msgs/String``,
  the covariance calibration each sensor asks for (``covariance_calibration`` of its section,
  made explicit by :func:`estimators.calibration.sensor_with_default`: ``"sim"`` for simulated
  grasps), so that a bag tracked back is calibrated as its store was.

Lets a ROS pipeline be exercised with simulated grasps (``inhand export DATA --formats
sensorbag``) and is what the import tests read back. Built on :class:`eval.export.BagWriter`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Literal

import numpy as np

from eval.export import BagWriter, ExportError, pose_with_covariance

#: default topics of a sensor bag: camera, tactile, gripper pose, gripper closed, pre-grasp pose
TOPICS = {"camera": "/camera/image_raw", "tactile": "/tactile/image_raw", "pose": "/gripper/pose",
          "closed": "/gripper/closed", "pregrasp": "/object/pregrasp",
          "camera_info": "/camera/camera_info", "camera_plane": "/camera/plane_info",
          "tactile_info": "/tactile/camera_info", "finger_rects": "/camera/finger_rects",
          "markers": "/tactile/markers", "camera_calibration": "/camera/covariance_calibration",
          "tactile_calibration": "/tactile/covariance_calibration"}
INFO_TYPE = "sensor_msgs/msg/CameraInfo"


def planar_k(hand_from_image: Any) -> np.ndarray:
    """(9,) ``K`` of the planar convention from a 2x3 ``hand_from_image`` affine without
    rotation (image axes along the hand axes); ExportError for anything else."""
    a = np.asarray(hand_from_image, np.float64)
    if a.shape != (2, 3) or abs(a[0, 1]) > 1e-12 or abs(a[1, 0]) > 1e-12 or a[0, 0] <= 0 or a[1, 1] <= 0:
        raise ExportError(f"hand_from_image {a.tolist()}: only axis-aligned scales travel as CameraInfo")
    return np.array([1 / a[0, 0], 0, -a[0, 2] / a[0, 0], 0, 1 / a[1, 1], -a[1, 2] / a[1, 1], 0, 0, 1])


def camera_info(bag: BagWriter, t_ns: int, *, k: np.ndarray, height: int, width: int,
                frame_id: str, model: str) -> Any:
    """A ``sensor_msgs/CameraInfo`` of ``k`` (9,) at ``height`` x ``width`` (ROS 1 or 2 field names)."""
    p = np.zeros(12)
    p[[0, 1, 2, 4, 5, 6, 10]] = [k[0], k[1], k[2], k[3], k[4], k[5], 1.0]
    fields = {"k": np.asarray(k, np.float64), "d": np.zeros(0), "r": np.eye(3).ravel(), "p": p}
    cls = bag.types[INFO_TYPE]
    if "K" in getattr(cls, "__dataclass_fields__", {}):
        fields = {key.upper(): v for key, v in fields.items()}
    roi = bag.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                        do_rectify=False)
    return cls(header=bag.header(t_ns, frame_id), height=int(height), width=int(width),
               distortion_model=model, binning_x=0, binning_y=0, roi=roi, **fields)


def _infos(bag: BagWriter, seq: Any, t_ns: int) -> dict[str, Any]:
    """The CameraInfo messages of ``seq``'s sensor metadata (those it has)."""
    from estimators.calibration import default_for, sensor_with_default

    sensor = sensor_with_default(seq.meta) if isinstance(seq.meta, dict) else {}
    cam, tac = sensor.get("camera", {}), sensor.get("tactile", {})
    out = {}
    if {"fx", "fy", "cx", "cy"} <= set(cam) and seq.camera is not None:
        k = np.array([cam["fx"], 0, cam["cx"], 0, cam["fy"], cam["cy"], 0, 0, 1], np.float64)
        out["camera_info"] = camera_info(bag, t_ns, k=k, height=seq.camera.shape[1],
                                         width=seq.camera.shape[2], frame_id="camera", model="plumb_bob")
    if "hand_from_image" in cam and seq.camera is not None:
        out["camera_plane"] = camera_info(bag, t_ns, k=planar_k(cam["hand_from_image"]),
                                          height=seq.camera.shape[1], width=seq.camera.shape[2],
                                          frame_id="camera", model="planar")
    out["finger_rects"] = [bag.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=int(u0), y_offset=int(v0), width=int(u1 - u0), height=int(v1 - v0), do_rectify=False)
        for u0, v0, u1, v1 in cam.get("finger_rects", [])]
    if "markers" in tac:
        out["markers"] = bag.types["std_msgs/msg/Bool"](data=bool(tac["markers"]))
    for name, sec, frames in (("camera", cam, seq.camera), ("tactile", tac, seq.tactile)):
        if frames is not None:  # the calibration the section asks for, explicit even when it is the default
            out[f"{name}_calibration"] = bag.types["std_msgs/msg/String"](data=default_for(sec))
    if "hand_from_image" in tac and seq.tactile is not None:
        out["tactile_info"] = camera_info(bag, t_ns, k=planar_k(tac["hand_from_image"]),
                                          height=seq.tactile.shape[1], width=seq.tactile.shape[2],
                                          frame_id="tactile", model="planar")
    return out


def image_message(bag: BagWriter, t_ns: int, frame: np.ndarray, *, encoding: str = "mono8",
                  frame_id: str = "camera") -> Any:
    """A ``sensor_msgs/Image``: (H, W) uint8 as mono8/mono16, (H, W, 3) RGB as rgb8/bgr8."""
    frame = np.asarray(frame)
    if encoding == "mono16":
        frame = frame.astype("<u2") * 257  # 0..255 -> 0..65535, little-endian
    elif encoding == "bgr8":
        frame = frame[..., ::-1]
    elif encoding not in ("mono8", "rgb8"):
        raise ExportError(f"image_message: encoding {encoding!r} not written (mono8, mono16, rgb8, bgr8)")
    data = np.ascontiguousarray(frame).view(np.uint8).ravel()
    h, w = frame.shape[:2]
    return bag.types["sensor_msgs/msg/Image"](
        header=bag.header(t_ns, frame_id), height=h, width=w, encoding=encoding,
        is_bigendian=0, step=data.size // h, data=data)


def compressed_message(bag: BagWriter, t_ns: int, frame: np.ndarray, *, fmt: str = "png",
                       frame_id: str = "camera") -> Any:
    """A ``sensor_msgs/CompressedImage`` (png or jpeg) of an (H, W) or (H, W, 3) RGB frame."""
    import cv2

    frame = np.asarray(frame)
    ok, buf = cv2.imencode(f".{'jpg' if fmt == 'jpeg' else fmt}",
                           frame[..., ::-1] if frame.ndim == 3 else frame)
    if not ok:
        raise ExportError(f"compressed_message: cannot encode a {frame.shape} frame as {fmt}")
    return bag.types["sensor_msgs/msg/CompressedImage"](
        header=bag.header(t_ns, frame_id), format=fmt, data=buf.ravel().astype(np.uint8))


def pose_stamped(bag: BagWriter, t_ns: int, pose: np.ndarray, frame_id: str = "world") -> Any:
    """A ``geometry_msgs/PoseStamped`` of a planar pose (mm, rad)."""
    inner = pose_with_covariance(bag, t_ns, pose, None, frame_id).pose.pose
    return bag.types["geometry_msgs/msg/PoseStamped"](header=bag.header(t_ns, frame_id), pose=inner)


def _write_grasp(bag: BagWriter, conns: dict[str, Any], seq: Any, start_ns: int,
                 compressed: bool) -> int:
    """One grasp's messages from ``start_ns``; returns the stamp (ns) of its last step."""
    t_ns = start_ns + np.round((np.asarray(seq.stamps, np.float64) - float(seq.stamps[0])) * 1e9
                               ).astype(np.int64)
    for key, msg in _infos(bag, seq, int(t_ns[0]) - 1_000_000).items():
        for j, m in enumerate(msg if isinstance(msg, list) else [msg]):
            if key in conns:  # a list (finger boxes) shares the stamp, 1 ns apart
                bag.write(conns[key], int(t_ns[0]) - 1_000_000 + j, m)
    if "pregrasp" in conns:  # the vision system's estimate, published just before contact
        t = int(t_ns[0]) - 1_000_000
        bag.write(conns["pregrasp"], t, pose_with_covariance(
            bag, t, np.asarray(seq.pregrasp_pose, float), np.asarray(seq.pregrasp_cov, float), "world"))
    for i, t in enumerate(t_ns):
        for key, frames in (("camera", seq.camera), ("tactile", seq.tactile)):
            frame = frames[i][..., 0] if frames[i].ndim == 3 and frames[i].shape[2] == 1 else frames[i]
            msg = (compressed_message(bag, t, frame) if compressed else
                   image_message(bag, t, frame, encoding="mono8" if frame.ndim == 2 else "rgb8"))
            bag.write(conns[key], t, msg)
        bag.write(conns["pose"], t, pose_stamped(bag, t, seq.gripper_poses[i]))
        if "closed" in conns:
            bag.write(conns["closed"], t, bag.types["std_msgs/msg/Bool"](data=True))
    return int(t_ns[-1])


def write_dataset_bag(path: Path | str, sequences: Iterable[Any], *, ros: Literal[1, 2] = 2,
                      storage: Literal["sqlite3", "mcap"] = "sqlite3", compressed: bool = False,
                      gap_s: float = 1.0, topics: dict[str, str] | None = None,
                      start_ns: int = 1_700_000_000_000_000_000) -> Path:
    """Several grasps in one sensor bag, ``gap_s`` apart, with the gripper state (Bool, true
    while grasping, false in the gaps), the pre-grasp estimate (PoseWithCovarianceStamped) and
    the calibration (CameraInfo, see the module docstring)."""
    names = {**TOPICS, **(topics or {})}
    image = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    types = {"camera": image, "tactile": image, "pose": "geometry_msgs/msg/PoseStamped",
             "closed": "std_msgs/msg/Bool", "pregrasp": "geometry_msgs/msg/PoseWithCovarianceStamped",
             "camera_info": INFO_TYPE, "camera_plane": INFO_TYPE, "tactile_info": INFO_TYPE,
             "finger_rects": "sensor_msgs/msg/RegionOfInterest", "markers": "std_msgs/msg/Bool",
             "camera_calibration": "std_msgs/msg/String", "tactile_calibration": "std_msgs/msg/String"}
    with BagWriter(path, ros=ros, storage=storage) as bag:
        conns = {k: bag.connection(names[k], types[k]) for k in types}
        t = int(start_ns)
        for seq in sequences:
            if seq.camera is None or seq.tactile is None or seq.gripper_poses is None:
                raise ExportError(f"{seq.name}: a sensor bag needs camera, tactile and gripper_poses")
            last = _write_grasp(bag, conns, seq, t, compressed)
            bag.write(conns["closed"], last + int(gap_s * 5e8), bag.types["std_msgs/msg/Bool"](data=False))
            t = last + int(gap_s * 1e9)
    return Path(path)


def write_sequence_bag(path: Path | str, seq: Any, *, ros: Literal[1, 2] = 2,
                       storage: Literal["sqlite3", "mcap"] = "sqlite3",
                       topics: tuple[str, str, str] = (TOPICS["camera"], TOPICS["tactile"], TOPICS["pose"]),
                       compressed: bool = False, start_ns: int = 1_700_000_000_000_000_000) -> Path:
    """One grasp as a sensor bag: camera, tactile and gripper pose at ``start_ns + seq.stamps``.

    Images are mono8 / rgb8 (png when ``compressed``); what the import tests read back.
    """
    with BagWriter(path, ros=ros, storage=storage) as bag:
        typ = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        conns = {"camera": bag.connection(topics[0], typ), "tactile": bag.connection(topics[1], typ),
                 "pose": bag.connection(topics[2], "geometry_msgs/msg/PoseStamped")}
        _write_grasp(bag, conns, seq, int(start_ns), compressed)
    return Path(path)
