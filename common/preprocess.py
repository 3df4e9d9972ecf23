"""Preprocessing shared by every source: resampling by time, grayscale, resize.

The paper records at 30 Hz and trains at 15 Hz on 80x120 camera and 160x120 tactile images
(Sec. IV-B). Simulator, importers, the streaming estimators and DGML's training loader all go
through these functions, so every path feeds the network the same pixels; they live in
``common`` because both ``estimators`` and ``dgml`` use them.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.errors import InputError


def resample_indices(stamps: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices into ``stamps`` (T,) seconds, increasing, nearest to a ``rate_hz`` grid.

    The grid starts at ``stamps[0]`` and ends at or before ``stamps[-1]``; each grid time takes
    the nearest recorded frame, so 30 Hz -> 15 Hz keeps every second frame exactly.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    if stamps.ndim != 1 or stamps.size == 0:
        raise InputError(f"stamps: expected a non-empty (T,) array, got shape {stamps.shape}")
    if stamps.size > 1 and not np.all(np.diff(stamps) > 0):
        raise InputError("stamps: must be strictly increasing")
    if not rate_hz > 0:
        raise InputError(f"rate_hz: must be positive, got {rate_hz}")
    n = int(np.floor((stamps[-1] - stamps[0]) * rate_hz + 1e-6)) + 1
    grid = stamps[0] + np.arange(n) / rate_hz
    right = np.clip(np.searchsorted(stamps, grid), 1, max(stamps.size - 1, 1))
    left = right - 1
    if stamps.size == 1:
        return np.zeros(n, dtype=np.int64)
    pick_right = np.abs(stamps[right] - grid) < np.abs(stamps[left] - grid)
    return np.where(pick_right, right, left).astype(np.int64)


def to_gray(frames: np.ndarray) -> np.ndarray:
    """(…, H, W, 3) RGB uint8 -> (…, H, W) uint8 (ITU-R 601 luma); (…, H, W) passes through."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8:
        raise InputError(f"frames: expected uint8, got {frames.dtype}")
    if frames.ndim >= 3 and frames.shape[-1] == 3:
        weights = np.array([0.299, 0.587, 0.114], dtype=np.float32)
        return np.clip(frames.astype(np.float32) @ weights + 0.5, 0, 255).astype(np.uint8)
    if frames.ndim >= 3 and frames.shape[-1] == 1:
        return frames[..., 0]
    return frames


def resize(frames: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize (T, H, W) or (T, H, W, C) uint8 frames to ``size_hw`` = (H', W') with area filter."""
    frames = np.asarray(frames)
    if frames.ndim not in (3, 4):
        raise InputError(f"frames: expected (T, H, W[, C]), got shape {frames.shape}")
    h, w = int(size_hw[0]), int(size_hw[1])
    if frames.shape[1:3] == (h, w):
        return frames
    interp = cv2.INTER_AREA if frames.shape[1] >= h else cv2.INTER_LINEAR
    out = [cv2.resize(f, (w, h), interpolation=interp) for f in frames]
    return np.stack(out).reshape((frames.shape[0], h, w) + frames.shape[3:])
