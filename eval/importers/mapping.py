"""The bag mapping file: which topics and frames hold which stream, and how to cut grasps.

A YAML file (read with ``yaml.safe_load``) validated by the pydantic model :class:`BagMapping`;
command-line options override its fields. Units: seconds, metres for gripper widths (as ROS
publishes them), millimetres and radians for the pre-grasp prior.

Example::

    camera_topic: /gripper/camera/image_raw
    tactile_topic: /gelsight/image/compressed
    pose_topic: /tf                # or a geometry_msgs/PoseStamped topic
    pose_frame: base_link:tool0    # parent:child of the TF chain (only for TF topics)
    rate_hz: 15
    grasp_topic: /gripper/joint_states
    grasp_width_m: 0.04            # JointState/Float: grasped while width < this
    object: mug
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from eval.errors import EvalError


class MappingError(EvalError):
    """The mapping file or an option is malformed; the message names the file and the field."""


class BagMapping(BaseModel):
    """Everything ``import-bag`` needs to turn a bag into grasps (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    camera_topic: str | None = None
    tactile_topic: str | None = None
    pose_topic: str | None = None
    #: ``parent:child`` frames of a TF chain (``tf2_msgs/TFMessage`` pose topics only).
    pose_frame: str | None = None
    rate_hz: float = Field(15.0, gt=0)
    #: streams are matched to camera frames by nearest stamp within this many seconds.
    sync_tolerance_s: float = Field(0.02, gt=0)
    #: ``header`` stamps (falling back to the bag time where a header stamp is zero) or ``bag``.
    stamp_source: Literal["header", "bag"] = "header"
    camera_size: tuple[int, int] = (80, 120)
    tactile_size: tuple[int, int] = (160, 120)
    tactile_channels: Literal[1, 3] = 1
    #: ``std_msgs/Bool`` (true = grasped), ``sensor_msgs/JointState`` or ``std_msgs/Float*``.
    grasp_topic: str | None = None
    grasp_width_m: float = Field(0.04, gt=0)
    #: JointState joints summed into the gripper width; empty = the first position.
    grasp_joints: tuple[str, ...] = ()
    #: explicit ``[t0, t1]`` grasps in seconds from the bag's first message.
    grasps: tuple[tuple[float, float], ...] = ()
    min_grasp_s: float = Field(0.2, ge=0)
    object: str = "unknown"
    known: bool = False
    motion: str = "recorded"
    #: pre-grasp object pose (x mm, y mm, theta rad) in the pose frame; default: the gripper
    #: pose at contact (the object frame at contact is the hand frame).
    #: the vision system's pre-grasp object pose (PoseWithCovarianceStamped or PoseStamped in
    #: the pose frame): per grasp the latest message at or before its first step
    pregrasp_topic: str | None = "/object/pregrasp"
    pregrasp_pose: tuple[float, float, float] | None = None
    pregrasp_sigma: tuple[float, float, float] = (2.0, 2.0, 0.035)
    #: Calibration topics at their defaults that a bag lacks are a warning naming the default
    #: used; a topic given in the mapping must be there. Frame sizes not given here are those of
    #: the planar CameraInfo topics (so a sensor bag round-trips), else the defaults above.
    #: ``meta["sensor"]`` sections (``camera``, ``tactile``) at the output resolution; a section
    #: given here is used as is, a missing one gets the folder importer's centred geometry
    #: from the mm-per-pixel values below (per *recorded* pixel).
    sensor: dict[str, Any] = Field(default_factory=dict)
    #: ``sensor_msgs/CameraInfo`` topic: with ``plane_distance_mm`` it gives the camera's
    #: ``hand_from_image`` (pinhole on the contact plane, image axes along the hand axes).
    camera_info_topic: str | None = "/camera/camera_info"
    #: ``sensor_msgs/CameraInfo`` topics in the planar convention (``eval.export_sensors``):
    #: the camera's contact plane and the tactile sensor, mm per pixel per axis
    camera_plane_topic: str | None = "/camera/plane_info"
    tactile_info_topic: str | None = "/tactile/camera_info"
    #: the camera's static finger boxes (``sensor_msgs/RegionOfInterest``) and whether the gel
    #: carries markers (``std_msgs/Bool``), as ``eval.export_sensors`` writes them
    finger_rects_topic: str | None = "/camera/finger_rects"
    markers_topic: str | None = "/tactile/markers"
    #: the covariance calibration each sensor asks for (``std_msgs/String``: "sim", "gelsight"
    #: or a calibration file), as ``eval.export_sensors`` writes it
    camera_calibration_topic: str | None = "/camera/covariance_calibration"
    tactile_calibration_topic: str | None = "/tactile/covariance_calibration"
    plane_distance_mm: float | None = Field(None, gt=0)
    camera_mm_per_px: float = Field(0.25, gt=0)
    tactile_mm_per_px: float = Field(0.0295, gt=0)

    @field_validator("camera_size", "tactile_size")
    @classmethod
    def _positive_size(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 1:
            raise ValueError(f"expected [height, width] of positive pixels, got {list(v)}")
        _bounded("max_image_side", max(v), "size")
        return v

    @field_validator("rate_hz")
    @classmethod
    def _bounded_rate(cls, v: float) -> float:
        _bounded("max_rate_hz", v, "rate")
        return v

    @field_validator("pose_frame")
    @classmethod
    def _frame_pair(cls, v: str | None) -> str | None:
        if v is not None and (v.count(":") != 1 or not all(v.split(":"))):
            raise ValueError(f"expected 'parent:child' frame names, got {v!r}")
        return v

    @field_validator("grasps")
    @classmethod
    def _ordered(cls, v: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for t0, t1 in v:
            if not t1 > t0 >= 0:
                raise ValueError(f"expected 0 <= t0 < t1 for every grasp, got [{t0}, {t1}]")
        return v

    @model_validator(mode="after")
    def _one_grasp_source(self) -> "BagMapping":
        if self.grasp_topic and self.grasps:
            raise ValueError("give either grasp_topic or grasps, not both")
        return self

    @property
    def tf_frames(self) -> tuple[str, str] | None:
        """``(parent, child)`` of :attr:`pose_frame`, or None."""
        if self.pose_frame is None:
            return None
        parent, child = self.pose_frame.split(":")
        return parent, child

    def require_topics(self, *, where: str) -> None:
        """Raise :class:`MappingError` unless camera, tactile and pose topics are all set."""
        missing = [k for k in ("camera_topic", "tactile_topic", "pose_topic") if not getattr(self, k)]
        if missing:
            raise MappingError(f"{where}: missing {', '.join(missing)} (give the option "
                               f"--{missing[0].replace('_', '-')} or set it in the mapping file)")
        if self.camera_topic == self.tactile_topic:
            raise MappingError(f"{where}: camera_topic and tactile_topic are both {self.camera_topic!r}")


def _bounded(name: str, value: float, what: str) -> None:
    from common.bounds import exceeded

    msg = exceeded(name, value, field=what)
    if msg:
        raise ValueError(msg)


def _describe(exc: ValidationError) -> str:
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err["loc"]) or "(top level)"
    return f"field '{field}': {err['msg']}"


def mapping_from_dict(data: dict[str, Any], *, where: str = "mapping") -> BagMapping:
    """Validate ``data``; errors name ``where`` and the field."""
    try:
        return BagMapping.model_validate(data)
    except ValidationError as exc:
        raise MappingError(f"{where}: {_describe(exc)}") from None


def load_mapping(path: Path | str | None, **overrides: Any) -> BagMapping:
    """Read a YAML mapping file (or none) and apply the non-None ``overrides`` on top."""
    data: dict[str, Any] = {}
    where = "options"
    if path is not None:
        path = Path(path)
        where = str(path)
        from eval.bounds import load_yaml

        loaded = load_yaml(path, what="mapping file")  # size-capped, no aliases
        if loaded is not None and not isinstance(loaded, dict):
            raise MappingError(f"{path}: expected a mapping of field: value, got "
                               f"{type(loaded).__name__}")
        data = dict(loaded or {})
    data.update({k: v for k, v in overrides.items() if v is not None})
    return mapping_from_dict(data, where=where)


def parse_grasps(text: str) -> tuple[tuple[float, float], ...]:
    """``"t0:t1,t0:t1"`` (seconds from the bag's start) -> ``((t0, t1), ...)``."""
    out = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            t0, t1 = (float(x) for x in part.split(":"))
        except ValueError:
            raise MappingError(f"--grasps: expected 't0:t1,t0:t1' in seconds, got {part!r}") from None
        out.append((t0, t1))
    return tuple(out)
