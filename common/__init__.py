"""Torch-free helpers that every package may import (the bottom of the layering).

``common`` imports only the standard library, numpy and OpenCV; nothing here imports
``fusion``, ``estimators``, ``dgml`` or ``eval``.
"""

from common.atomic import atomic_write_bytes, atomic_write_text

__all__ = ["atomic_write_bytes", "atomic_write_text"]
