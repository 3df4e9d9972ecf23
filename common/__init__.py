"""Torch-free helpers that every package may import (the bottom of the layering).

``common`` imports only the standard library, numpy and OpenCV; nothing here imports
``fusion``, ``estimators``, ``dgml`` or ``eval``.
"""

from __future__ import annotations

from common.atomic import atomic_write_bytes, atomic_write_text
from common.errors import InputError
from common.lazy import lazy_exports

_LAZY = {
    "resample_indices": "common.preprocess",
    "resize": "common.preprocess",
    "to_gray": "common.preprocess",
}

__all__ = ["InputError", "atomic_write_bytes", "atomic_write_text", "resample_indices", "resize", "to_gray"]

__getattr__ = lazy_exports(__name__, _LAZY)
