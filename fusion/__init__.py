"""SE(2) math, value types, measurement models and trackers (numpy, gtsam, filterpy only)."""

from fusion.errors import FusionError
from fusion.types import Measurement, PoseEstimate

__all__ = ["FusionError", "Measurement", "PoseEstimate"]
