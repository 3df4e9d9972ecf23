"""The in-memory ``Sequence``: one grasp of camera, tactile, poses and ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from eval.errors import DatasetError

#: Arrays a sequence may hold, with their dtype kind and rank(s); ``T`` is the first axis.
ARRAY_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "stamps": ("f", (1,)),
    "camera": ("u", (3,)),
    "tactile": ("u", (3, 4)),
    "gripper_poses": ("f", (2,)),
    "ground_truth": ("f", (2,)),
}


@dataclass(frozen=True)
class Sequence:
    """One grasp.

    stamps: (T,) float64 s, strictly increasing. camera: (T, H, W) uint8 or None.
    tactile: (T, H, W) or (T, H, W, C) uint8 or None. gripper_poses: (T, 3) float64 mm/mm/rad
    (``H_R_Gt``) or None. ground_truth: (T, 3) float64 pose changes ``H_O1_Ot`` or None.
    pregrasp_pose: (3,) the pre-grasp object pose estimate ``H_R_O1``; pregrasp_cov: (3, 3).
    meta: JSON-serialisable dict: ``object``, ``known``, ``motion``, ``source``, ``generator``,
    ``sensor`` (e.g. ``tactile_mm_per_px``, camera calibration) and anything else.
    """

    name: str
    stamps: np.ndarray
    camera: np.ndarray | None = None
    tactile: np.ndarray | None = None
    gripper_poses: np.ndarray | None = None
    ground_truth: np.ndarray | None = None
    pregrasp_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pregrasp_cov: np.ndarray = field(default_factory=lambda: np.eye(3))
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        problems = check_arrays(self.name, self.arrays())
        if problems:
            raise DatasetError(problems[0])
        if np.asarray(self.pregrasp_pose).shape != (3,):
            raise DatasetError(f"{self.name}: pregrasp_pose must have shape (3,)")
        if np.asarray(self.pregrasp_cov).shape != (3, 3):
            raise DatasetError(f"{self.name}: pregrasp_cov must have shape (3, 3)")
        if self.length < 1:
            raise DatasetError(f"{self.name}: no steps (stamps is empty)")

    @property
    def length(self) -> int:
        return int(np.asarray(self.stamps).shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """The non-None array fields by name."""
        return {k: getattr(self, k) for k in ARRAY_FIELDS if getattr(self, k) is not None}


def check_arrays(name: str, arrays: Mapping[str, Any]) -> list[str]:
    """Problems with a sequence's arrays (shape, dtype, length, stamps, NaN), one line each."""
    problems: list[str] = []
    if "stamps" not in arrays:
        return [f"{name}: stamps missing"]
    length = arrays["stamps"].shape[0] if arrays["stamps"].ndim == 1 else -1
    for key, arr in arrays.items():
        if key not in ARRAY_FIELDS:
            continue
        kind, ranks = ARRAY_FIELDS[key]
        if arr.dtype.kind != kind or (kind == "u" and arr.dtype != np.uint8):
            problems.append(f"{name}/{key}: dtype {arr.dtype}, expected "
                            f"{'uint8' if kind == 'u' else 'float'}")
        if arr.ndim not in ranks:
            problems.append(f"{name}/{key}: shape {arr.shape}, expected rank {' or '.join(map(str, ranks))}")
        elif arr.shape[0] != length:
            problems.append(f"{name}/{key}: length {arr.shape[0]}, expected {length} (as stamps)")
        elif key in ("gripper_poses", "ground_truth") and arr.shape[1] != 3:
            problems.append(f"{name}/{key}: shape {arr.shape}, expected (T, 3)")
    problems += _check_values(name, arrays)
    return problems


def _check_values(name: str, arrays: Mapping[str, Any]) -> list[str]:
    problems = []
    stamps = np.asarray(arrays["stamps"])
    if stamps.ndim == 1 and stamps.size > 1 and not np.all(np.diff(stamps) > 0):
        bad = int(np.argmax(np.diff(stamps) <= 0)) + 1
        problems.append(f"{name}/stamps: not strictly increasing at index {bad}")
    if stamps.ndim == 1 and not np.all(np.isfinite(stamps)):
        problems.append(f"{name}/stamps: non-finite values")
    for key in ("gripper_poses", "ground_truth"):
        arr = arrays.get(key)
        if arr is not None and arr.dtype.kind == "f" and not np.all(np.isfinite(np.asarray(arr))):
            bad = int(np.argmax(~np.isfinite(np.asarray(arr)).all(axis=-1)))
            problems.append(f"{name}/{key}: NaN or inf at step {bad}")
        elif arr is not None and arr.dtype.kind == "f" and arr.ndim == 2 and arr.shape[1] >= 2:
            from common.bounds import exceeded

            big = float(np.abs(arr[:, :2]).max(initial=0.0))
            msg = exceeded("max_abs_position_mm", big, field=f"{name}/{key}: position")
            problems += [msg] if msg else []
    return problems


def check_prior_and_sensor(name: str, *, pregrasp_pose: Any, pregrasp_cov: Any,
                           meta: Mapping[str, Any], shapes: Mapping[str, tuple[int, ...]]
                           ) -> list[str]:
    """Problems with the pre-grasp prior (finite pose, symmetric positive definite covariance)
    and with frame sizes against ``meta["sensor"]`` (``height`` / ``width`` / ``channels``);
    ``shapes``: array name -> shape. What the store checks on every read and validate reports."""
    problems = []
    pose, cov = np.asarray(pregrasp_pose, np.float64), np.asarray(pregrasp_cov, np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        problems.append(f"{name}/pregrasp_pose: expected 3 finite numbers, got {pose.tolist()}")
    if cov.shape != (3, 3) or not _spd(cov):
        problems.append(f"{name}/pregrasp_cov: not a symmetric positive definite 3x3 matrix")
    sensor = meta.get("sensor", {}) if isinstance(meta, Mapping) else {}
    for key in ("camera", "tactile"):
        sec, shape = sensor.get(key) if isinstance(sensor, Mapping) else None, shapes.get(key)
        if sec is not None and not isinstance(sec, Mapping):  # estimators read it as one
            problems.append(f"{name}/meta.sensor.{key}: expected a mapping, got {str(sec)[:40]!r}")
        if not isinstance(sec, Mapping) or shape is None or len(shape) < 3:
            continue
        want = (sec.get("height"), sec.get("width"))
        if None not in want and tuple(shape[1:3]) != tuple(want):
            problems.append(f"{name}/{key}: frames are {shape[1]}x{shape[2]}, meta.sensor.{key} "
                            f"says {want[0]}x{want[1]} (height x width)")
        ch = shape[3] if len(shape) == 4 else 1
        if key == "tactile" and sec.get("channels") not in (None, ch):
            problems.append(f"{name}/{key}: frames have {ch} channel(s), meta.sensor.{key} "
                            f"says {sec.get('channels')}")
    return problems


def _spd(cov: np.ndarray) -> bool:
    if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True
