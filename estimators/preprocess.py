"""Alias of :mod:`common.preprocess` (moved there so that ``dgml`` can share it without
importing ``estimators``); new code imports ``common.preprocess``."""

from common.preprocess import resample_indices, resize, to_gray

__all__ = ["resample_indices", "resize", "to_gray"]
