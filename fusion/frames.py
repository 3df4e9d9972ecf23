"""Ground truth from the paper's formula (Anzai & Takahashi 2020, Sec. IV-B, Eq. 6).

``H_O1_Ot = inv(H_R_O1) . H_R_Ot``; with the object fixed to the table and the gripper moving,
``H_R_Ot = inv(H_R_Gt)`` from forward kinematics. The same function serves the simulator and
every importer, so simulated and recorded ground truth are computed by one code path.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from fusion import se2


def pose_changes(
    poses: np.ndarray,
    *,
    moving: Literal["gripper", "object"] = "gripper",
    hand_frame: bool = True,
) -> np.ndarray:
    """Pose changes ``H_O1_Ot = inv(H_R_O1) . H_R_Ot`` relative to step 1 (paper Eq. 6).

    ``poses``: (T, 3) float64, mm/mm/rad. ``moving="gripper"``: gripper poses ``H_R_Gt`` with
    the object fixed (the paper's set-up), ``H_R_Ot = inv(H_R_Gt)``. ``moving="object"``:
    object poses ``H_R_Ot`` directly.

    ``hand_frame=True`` first re-expresses gripper poses relative to the grasp pose
    (``H_R_G1 = I``), i.e. the robot frame R is put at the grasp point as the paper's formula
    assumes, so the result is expressed in the hand's coordinate system at contact whatever
    frame the recorded poses use. ``hand_frame=False`` applies the formula to the poses as given.
    Returns (T, 3) float64; row 0 is zero.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1:
        raise ValueError(f"poses: expected shape (T, 3) with T >= 1, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses: values must be finite")
    if moving not in ("gripper", "object"):
        raise ValueError(f"moving: expected 'gripper' or 'object', got {moving!r}")
    if moving == "gripper":
        if hand_frame:
            poses = se2.between(poses[:1], poses)
        object_poses = se2.inverse(poses)
    else:
        object_poses = poses
    changes = se2.between(object_poses[:1], object_poses)
    changes[0] = 0.0
    return changes


def absolute_poses(pregrasp: np.ndarray, changes: np.ndarray) -> np.ndarray:
    """``H_R_Ot = H_R_O1 . H_O1_Ot``: chain (T, 3) changes onto the (3,) pre-grasp pose (paper).

    Exact when the object's frame at contact is the hand frame (``pregrasp`` equals the gripper
    pose at contact) and the gripper holds still; :func:`world_poses` is the general form.
    """
    return se2.compose(np.asarray(pregrasp, dtype=np.float64)[None, :], changes)


def in_hand_poses(changes: np.ndarray, *, gripper0: np.ndarray, pregrasp: np.ndarray) -> np.ndarray:
    """Object poses in the gripper frame (T, 3): ``q_t = dp_t . inv(G_0) . P``.

    ``changes`` (T, 3) are hand-frame pose changes from :func:`pose_changes` (``hand_frame=True``),
    which act on the left of the in-hand pose; ``gripper0`` (3,) is ``H_R_G`` at contact and
    ``pregrasp`` (3,) the object's pre-grasp pose ``H_R_O`` in the robot frame.
    """
    q0 = se2.between(np.asarray(gripper0, np.float64), np.asarray(pregrasp, np.float64))
    return se2.compose(np.asarray(changes, np.float64), q0[None, :])


def world_poses(changes: np.ndarray, *, gripper0: np.ndarray, pregrasp: np.ndarray,
                grippers: np.ndarray | None = None) -> np.ndarray:
    """Object poses in the robot frame (T, 3): ``H_R_Ot = H_R_Gt . q_t``.

    ``grippers`` (T, 3) are the gripper poses at each step; None means the gripper holds still at
    ``gripper0`` (the object only slides in the hand), which reduces to :func:`absolute_poses`
    when ``pregrasp == gripper0``. With the paper's set-up (object fixed, gripper moving) the
    result is the constant ``pregrasp``.
    """
    q = in_hand_poses(changes, gripper0=gripper0, pregrasp=pregrasp)
    g = np.broadcast_to(np.asarray(gripper0, np.float64), q.shape) if grippers is None else grippers
    return se2.compose(g, q)
