"""Estimators: sensor frames in, relative-pose ``Measurement``s out."""

from estimators.errors import EstimatorError

__all__ = ["EstimatorError"]
