"""Which optional topics of a bag the importer reads, and what stands in for a calibration
topic the bag lacks: every stand-in is named in a warning, never a silent fallback (used by
:mod:`eval.importers.rosbag`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eval.importers.mapping import BagMapping

#: what is used instead of a calibration topic the bag lacks (named in the warning)
DEFAULTS_USED = {
    "camera_info_topic": "camera fx = image width, centred (or the mapping's sensor.camera)",
    "camera_plane_topic": "camera_mm_per_px per recorded pixel, centred (or sensor.camera)",
    "tactile_info_topic": "tactile_mm_per_px per recorded pixel, centred (or sensor.tactile)",
    "pregrasp_topic": "the mapping's pregrasp_pose, else the gripper pose at contact",
    "finger_rects_topic": "no finger boxes (or sensor.camera.finger_rects)",
    "markers_topic": "markers: true (or sensor.tactile.markers)",
    "camera_calibration_topic": "covariance calibration 'gelsight' (a real sensor's one-pixel floor; "
                                "or sensor.camera.covariance_calibration)",
    "tactile_calibration_topic": "covariance calibration 'gelsight' (a real sensor's one-pixel floor; "
                                 "or sensor.tactile.covariance_calibration)"}


def wanted(reader: Any, m: BagMapping, key: str) -> bool:
    """Whether the optional topic ``key`` is read: it is in the bag, or the mapping named it
    explicitly (then the importer refuses it when absent)."""
    topic = getattr(m, key)
    return bool(topic) and (key in m.model_fields_set or
                            any(c.topic == topic and c.msgcount > 0 for c in reader.connections))


def missing_calibration(reader: Any, bag: Path, m: BagMapping) -> list[str]:
    """Warnings for calibration topics at their defaults that the bag does not have and the
    mapping does not replace (never a silent fallback)."""
    given = {"camera_info_topic": "camera", "camera_plane_topic": "camera", "tactile_info_topic": "tactile",
             "finger_rects_topic": "camera", "markers_topic": "tactile",
             "camera_calibration_topic": "camera", "tactile_calibration_topic": "tactile"}
    notes = []
    for key, what in DEFAULTS_USED.items():
        replaced = (given.get(key) in m.sensor) or (key == "pregrasp_topic" and m.pregrasp_pose)
        if getattr(m, key) and not wanted(reader, m, key) and not replaced:
            notes.append(f"{bag}: no {getattr(m, key)!r} in the bag ({key}); using {what}")
    return notes
