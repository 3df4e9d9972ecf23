"""A small content-keyed memo for per-frame results that several estimators ask for in one step
(frame-quality statistics, the gel's high-pass): computed once per distinct frame."""

from __future__ import annotations

import threading
from typing import Any, Callable, Generic, Hashable, TypeVar

import numpy as np

T = TypeVar("T")


class ContentMemo(Generic[T]):
    """The last ``size`` results of ``compute(array, key)``, looked up by the array's content
    (shape, dtype and every element) and ``key``. A hit is verified against a private copy, so a
    caller that reuses or mutates its buffer never gets another frame's result; results are
    shared between callers (make arrays in them read-only). Thread-safe (parallel estimators)."""

    def __init__(self, compute: Callable[[np.ndarray, Any], T], *, size: int):
        self._compute, self.size = compute, size
        self._items: list[tuple[np.ndarray, Hashable, T]] = []
        self._lock = threading.Lock()

    def get(self, array: np.ndarray, key: Hashable) -> T:
        with self._lock:
            for img, k, out in self._items:
                if k == key and img.shape == array.shape and img.dtype == array.dtype \
                        and np.array_equal(img, array):
                    return out
        out = self._compute(array, key)
        with self._lock:
            self._items = [(array.copy(), key, out)] + self._items[:self.size - 1]
        return out
