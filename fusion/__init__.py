"""SE(2) math, value types, measurement models and trackers (numpy, gtsam, filterpy only)."""

from __future__ import annotations

from common.lazy import lazy_exports
from fusion.errors import FusionError
from fusion.types import Measurement, PoseEstimate

_LAZY = {
    "InHandTracker": "fusion.api",
    "TrackState": "fusion.api",
    "GateCovarianceModel": "fusion.gate_covariance",
    "Estimator": "fusion.protocols",
    "Frame": "fusion.protocols",
}

__all__ = ["Estimator", "Frame", "FusionError", "GateCovarianceModel", "InHandTracker", "Measurement", "PoseEstimate", "TrackState"]

__getattr__ = lazy_exports(__name__, _LAZY)
