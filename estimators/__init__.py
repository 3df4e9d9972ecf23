"""Estimators: sensor frames in, relative-pose ``Measurement``s out; ``build`` (the one
factory) turns a typed :class:`InHandConfig` into an ``InHandTracker``."""

from __future__ import annotations

from common.lazy import lazy_exports
from estimators.errors import EstimatorError

_LAZY = {
    "EstimatorConfig": "estimators.factory",
    "InHandConfig": "estimators.factory",
    "TrackerConfig": "estimators.factory",
    "build": "estimators.factory",
    "build_classical": "estimators.runner",
    "DGMLEstimator": "estimators.dgml",
}

__all__ = ["DGMLEstimator", "EstimatorConfig", "EstimatorError", "InHandConfig", "TrackerConfig", "build", "build_classical"]

__getattr__ = lazy_exports(__name__, _LAZY)
