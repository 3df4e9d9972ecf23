"""Sensor geometry: the calibration the simulator writes to ``meta["sensor"]``.

Hand frame: origin at the gripper centre on the contact plane, x along image columns, y along
rows. The camera sits at the gripper centre at ``plane_distance_mm`` from the object's plane and
looks straight at it, so the pinhole projection of that plane is the similarity
``(x, y) = Z / f * ((u, v) - (cx, cy))``. The GelSight window is centred on the hand origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraGeometry:
    """Pinhole camera over the contact plane; ``finger_rects`` are [u0, v0, u1, v1) pixel boxes."""

    height: int = 80
    width: int = 120
    focal_px: float = 64.0
    plane_distance_mm: float = 80.0
    background_distance_mm: float = 140.0
    #: shipped estimator covariance calibration for this camera (see TactileGeometry)
    covariance_calibration: str = "sim"

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2

    def hand_from_image(self, depth_mm: float | None = None) -> np.ndarray:
        """3x3 affine: hand (x, y, 1) mm from pixel (u, v, 1) on the plane at ``depth_mm``."""
        s = (self.plane_distance_mm if depth_mm is None else depth_mm) / self.focal_px
        return np.array([[s, 0, -s * self.cx], [0, s, -s * self.cy], [0, 0, 1.0]])

    def finger_rects(self) -> list[list[int]]:
        """The two fingertips seen at the top and bottom of the view (paper Fig. 2)."""
        fw = int(round(0.12 * self.height))
        u0, u1 = int(round(0.18 * self.width)), int(round(0.82 * self.width))
        return [[u0, 0, u1, fw], [u0, self.height - fw, u1, self.height]]

    def meta(self) -> dict:
        return {"height": self.height, "width": self.width, "fx": self.focal_px,
                "fy": self.focal_px, "cx": self.cx, "cy": self.cy,
                "plane_distance_mm": self.plane_distance_mm,
                "hand_from_image": self.hand_from_image()[:2].tolist(),
                "finger_rects": self.finger_rects(),
                "covariance_calibration": self.covariance_calibration}


@dataclass(frozen=True)
class TactileGeometry:
    """GelSight window centred on the hand origin, ``mm_per_px`` at the gel surface."""

    height: int = 160
    width: int = 120
    mm_per_px: float = 0.15
    channels: int = 1
    markers: bool = False
    #: which shipped estimator covariance calibration fits frames of this sensor
    #: (:func:`estimators.calibration.default_for`): the default gel is the simulator's own
    covariance_calibration: str = "sim"

    def hand_from_image(self) -> np.ndarray:
        s = self.mm_per_px
        cx, cy = (self.width - 1) / 2, (self.height - 1) / 2
        return np.array([[s, 0, -s * cx], [0, s, -s * cy], [0, 0, 1.0]])

    def meta(self) -> dict:
        return {"height": self.height, "width": self.width, "channels": self.channels,
                "mm_per_px": self.mm_per_px, "hand_from_image": self.hand_from_image()[:2].tolist(),
                "markers": self.markers, "covariance_calibration": self.covariance_calibration}


def pose_matrix(pose: np.ndarray) -> np.ndarray:
    """3x3 homogeneous matrix of one SE(2) pose (x mm, y mm, theta rad)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([[c, -s, pose[0]], [s, c, pose[1]], [0, 0, 1.0]])


def warp_matrix(tex_from_object: np.ndarray, object_in_hand: np.ndarray,
                hand_from_image: np.ndarray) -> np.ndarray:
    """2x3 map image pixel -> texture pixel for ``cv2.warpAffine(..., WARP_INVERSE_MAP)``.

    ``object_in_hand`` (3,) is the in-hand object pose q_t; a pixel's hand point h maps to the
    object point inv(q_t) h, then to the texture pixel.
    """
    x, y, th = object_in_hand
    c, s = np.cos(th), np.sin(th)
    object_from_hand = np.array([[c, s, -(c * x + s * y)], [-s, c, s * x - c * y], [0, 0, 1.0]])
    return (tex_from_object @ object_from_hand @ hand_from_image)[:2]
