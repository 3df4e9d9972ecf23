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
    return problems
