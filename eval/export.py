"""Trajectory export: TUM files (evo), CSV with covariances, ROS bags of poses with covariance.

Pure formatting functions (``tum_text``, ``csv_text``, ``ros_covariance``) plus writers that go
through a temporary file or directory and a rename, so an interrupted export leaves no half
file. Inside, poses are ``(x mm, y mm, theta rad)``; TUM and ROS use metres and quaternions
(rotation about z for planar poses).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from eval.errors import EvalError
from eval.store import atomic_write_text


class ExportError(EvalError):
    """An export input is malformed or the target cannot be written; names file and field."""


#: CSV columns after the pose: the upper triangle of the 3x3 covariance (mm^2, mm rad, rad^2).
COV_COLUMNS = ("var_x_mm2", "cov_xy_mm2", "cov_xtheta_mm_rad", "var_y_mm2",
               "cov_ytheta_mm_rad", "var_theta_rad2")
_TRIU = np.triu_indices(3)


@dataclass(frozen=True)
class PoseTrack:
    """stamps (T,) s; poses (T, 3) mm/mm/rad; covariances (T, 3, 3) or None; ROS frame id."""

    stamps: np.ndarray
    poses: np.ndarray
    covariances: np.ndarray | None = None
    frame_id: str = "world"

    def __post_init__(self) -> None:
        _check(self.stamps, self.poses, self.covariances, where="PoseTrack")


def _check(stamps: Any, poses: Any, covs: Any, *, where: str) -> None:
    stamps, poses = np.asarray(stamps), np.asarray(poses)
    if stamps.ndim != 1 or poses.shape != (stamps.shape[0], 3):
        raise ExportError(f"{where}: expected stamps (T,) and poses (T, 3), got "
                          f"{stamps.shape} and {poses.shape}")
    if covs is not None and np.asarray(covs).shape != (stamps.shape[0], 3, 3):
        raise ExportError(f"{where}: expected covariances (T, 3, 3), got {np.asarray(covs).shape}")
    if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
        raise ExportError(f"{where}: stamps and poses must be finite")


def quaternion_from_yaw(theta: np.ndarray) -> np.ndarray:
    """(T,) rad -> (T, 4) unit quaternions ``(qx, qy, qz, qw)`` about z."""
    half = 0.5 * np.asarray(theta, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def tum_text(stamps: np.ndarray, poses: np.ndarray) -> str:
    """TUM lines ``stamp tx ty tz qx qy qz qw`` (s, m, unit quaternion) for (T, 3) mm/rad poses."""
    _check(stamps, poses, None, where="tum")
    poses = np.asarray(poses, dtype=np.float64)
    q = quaternion_from_yaw(poses[:, 2])
    rows = np.column_stack([np.asarray(stamps, np.float64), poses[:, :2] * 1e-3,
                            np.zeros(len(poses)), q])
    return "".join(f"{r[0]:.9f} " + " ".join(f"{v:.9g}" for v in r[1:]) + "\n" for r in rows)


def write_tum(path: Path | str, stamps: np.ndarray, poses: np.ndarray) -> Path:
    """Write a TUM trajectory file atomically; returns its path."""
    path = Path(path)
    atomic_write_text(path, "# timestamp tx ty tz qx qy qz qw\n" + tum_text(stamps, poses))
    return path


def read_tum(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """A TUM file -> stamps (T,) s and planar poses (T, 3) mm/mm/rad (yaw of the quaternion)."""
    path = Path(path)
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: not a TUM trajectory ({exc})") from None
    if data.shape[1] != 8:
        raise ExportError(f"{path}: expected 8 columns 'stamp tx ty tz qx qy qz qw', "
                          f"got {data.shape[1]}")
    qx, qy, qz, qw = data[:, 4:8].T
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return data[:, 0], np.column_stack([data[:, 1:3] * 1e3, yaw])


def csv_text(stamps: np.ndarray, poses: np.ndarray, covariances: np.ndarray | None = None,
             *, extras: Mapping[str, np.ndarray] | None = None) -> str:
    """CSV with a header: stamp, x_mm, y_mm, theta_rad, the covariance triangle, extra columns."""
    _check(stamps, poses, covariances, where="csv")
    n = len(stamps)
    cols: dict[str, np.ndarray] = {"stamp_s": np.asarray(stamps, np.float64)}
    for i, key in enumerate(("x_mm", "y_mm", "theta_rad")):
        cols[key] = np.asarray(poses, np.float64)[:, i]
    if covariances is not None:
        tri = np.asarray(covariances, np.float64)[:, _TRIU[0], _TRIU[1]]
        cols.update({key: tri[:, i] for i, key in enumerate(COV_COLUMNS)})
    for key, val in (extras or {}).items():
        val = np.asarray(val, dtype=np.float64)
        if val.shape != (n,):
            raise ExportError(f"csv: extra column {key!r} has shape {val.shape}, expected ({n},)")
        cols[key] = val
    lines = [",".join(cols)]
    lines += [",".join(f"{c[i]:.9g}" for c in cols.values()) for i in range(n)]
    return "\n".join(lines) + "\n"


def write_csv(path: Path | str, stamps: np.ndarray, poses: np.ndarray,
              covariances: np.ndarray | None = None, *,
              extras: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write :func:`csv_text` atomically; returns the path."""
    path = Path(path)
    atomic_write_text(path, csv_text(stamps, poses, covariances, extras=extras))
    return path


def _rb(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ros_covariance(cov: np.ndarray | None, theta: float = 0.0, *, unobserved: float = 1e-9) -> np.ndarray:
    """A (3, 3) tangent covariance (mm, rad) of a pose with yaw ``theta`` -> ROS 36 floats.

    The conversion is the tracker API's one (``fusion.api.TrackState.to_ros_pose_with_covariance``:
    metres, covariance rotated from the pose tangent to the parent frame's axes,
    ``Rb(theta) C Rb(theta)^T``); here z, roll and pitch, fixed by the planar model, get the tiny
    variance ``unobserved`` so that the 6x6 stays positive definite for consumers that factor it.
    None (or an all-zero reference covariance) -> zeros.
    """
    if cov is None:
        return np.zeros(36)
    cov = np.asarray(cov, np.float64)
    if not np.any(cov):
        out = np.zeros((6, 6))
    else:
        from fusion.api import TrackState
        from fusion.types import PoseEstimate

        est = PoseEstimate(np.array([0.0, 0.0, float(theta)]), cov, 0.0)
        state = TrackState(index=0, stamp=0.0, change=est, in_hand=est, world=est)
        out = np.array(state.to_ros_pose_with_covariance(frame="world", unit="m")["covariance"]).reshape(6, 6)
    out[2, 2] = out[3, 3] = out[4, 4] = unobserved
    return out.ravel()


def planar_covariance(ros_cov: np.ndarray, theta: float) -> np.ndarray:
    """Inverse of :func:`ros_covariance`: ROS 36 floats of a pose with yaw ``theta`` -> (3, 3)
    tangent covariance in mm, rad."""
    c6 = np.asarray(ros_cov, np.float64).reshape(6, 6)
    idx = [0, 1, 5]
    scale = np.array([1e3, 1e3, 1.0])
    rb = _rb(theta)
    return rb.T @ (c6[np.ix_(idx, idx)] * np.outer(scale, scale)) @ rb


class BagWriter:
    """Writes a ROS 1 ``.bag`` or a ROS 2 bag (sqlite3 or mcap) through a temporary path.

    Use as a context manager; the bag appears at ``path`` only if the block succeeds.
    ``types`` holds the message classes of the matching type store (ROS 1 Noetic, ROS 2 Humble).
    """

    def __init__(self, path: Path | str, *, ros: Literal[1, 2] = 2,
                 storage: Literal["sqlite3", "mcap"] = "sqlite3"):
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError:  # pragma: no cover - depends on the environment
            raise ExportError("writing bags needs the optional extra: pip install 'inhand[ros]'") from None
        if ros not in (1, 2) or storage not in ("sqlite3", "mcap"):
            raise ExportError(f"{path}: ros must be 1 or 2 and storage sqlite3 or mcap, "
                              f"got {ros!r}, {storage!r}")
        self.path, self.ros, self.storage = Path(path), ros, storage
        if ros == 1 and self.path.suffix != ".bag":
            raise ExportError(f"{path}: a ROS 1 bag must end in '.bag'")
        self.store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.store.fielddefs:  # the Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg
            self.store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                   "tf2_msgs/msg/TFMessage"))
        self.types = self.store.types
        self._tmpdir: Path | None = None
        self._writer: Any = None

    def __enter__(self) -> "BagWriter":
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".tmp-{self.path.name}-", dir=self.path.parent))
        tmp = self._tmpdir / self.path.name
        if self.ros == 1:
            self._writer = Writer1(tmp)
        else:
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(tmp, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def header(self, t_ns: int, frame_id: str) -> Any:
        """A ``std_msgs/Header`` of this ROS version at ``t_ns`` nanoseconds."""
        stamp = self.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000),
                                                          nanosec=int(t_ns % 1_000_000_000))
        extra = {"seq": 0} if self.ros == 1 else {}
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **extra)

    def connection(self, topic: str, msgtype: str) -> Any:
        return self._writer.add_connection(topic, msgtype, typestore=self.store)

    def write(self, connection: Any, t_ns: int, msg: Any) -> None:
        typ = connection.msgtype
        raw = self.store.serialize_ros1(msg, typ) if self.ros == 1 else self.store.serialize_cdr(msg, typ)
        self._writer.write(connection, int(t_ns), raw)

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        assert self._tmpdir is not None
        try:
            self._writer.close()
            if exc_type is None:
                if self.path.is_dir():
                    shutil.rmtree(self.path)
                os.replace(self._tmpdir / self.path.name, self.path)
        finally:
            shutil.rmtree(self._tmpdir, ignore_errors=True)


def pose_with_covariance(bag: BagWriter, t_ns: int, pose: np.ndarray, cov: np.ndarray | None,
                         frame_id: str) -> Any:
    """A ``geometry_msgs/PoseWithCovarianceStamped`` for a planar pose (mm, rad)."""
    T = bag.types
    q = quaternion_from_yaw(np.asarray([pose[2]]))[0]
    p = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(pose[0]) * 1e-3, y=float(pose[1]) * 1e-3, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=ros_covariance(cov, float(pose[2])))
    return T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=bag.header(t_ns, frame_id), pose=pwc)


def write_pose_bag(path: Path | str, tracks: Mapping[str, PoseTrack], *, ros: Literal[1, 2] = 2,
                   storage: Literal["sqlite3", "mcap"] = "sqlite3") -> Path:
    """Write each ``topic -> PoseTrack`` as ``geometry_msgs/PoseWithCovarianceStamped`` messages."""
    typ = "geometry_msgs/msg/PoseWithCovarianceStamped"
    with BagWriter(path, ros=ros, storage=storage) as bag:
        for topic, track in tracks.items():
            conn = bag.connection(topic, typ)
            covs = track.covariances
            for i, (stamp, pose) in enumerate(zip(track.stamps, track.poses)):
                t_ns = int(round(float(stamp) * 1e9))
                bag.write(conn, t_ns, pose_with_covariance(
                    bag, t_ns, pose, None if covs is None else covs[i], track.frame_id))
    return Path(path)
