"""Torch-free helpers that every package may import (the bottom of the layering).

``common`` imports only the standard library, numpy and OpenCV; nothing here imports
``fusion``, ``estimators``, ``dgml`` or ``eval``.
"""

from common.atomic import atomic_write_bytes, atomic_write_text
from common.errors import InputError

__all__ = ["InputError", "atomic_write_bytes", "atomic_write_text"]
