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


class IdentityMemo(Generic[T]):
    """The last ``size`` results of ``compute(obj)``, looked up by the object itself (``is``),
    most recently used first: for one estimator's arrays that it keeps and never mutates (a
    keyframe, a depth map), where a content check would cost as much as the result. The
    objects are held here, so an id cannot be reused while it is cached. One estimator's
    state: not thread-safe."""

    def __init__(self, compute: Callable[[Any], T], *, size: int):
        self._compute, self.size = compute, size
        self._items: list[tuple[Any, T]] = []

    def get(self, obj: Any) -> T:
        hit = next((e for e in self._items if e[0] is obj), None)
        out = self._compute(obj) if hit is None else hit[1]
        self._items = [(obj, out)] + [e for e in self._items if e[0] is not obj][:self.size - 1]
        return out
