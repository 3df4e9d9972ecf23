"""Chaining windowed DGML outputs into changes since the grasp start (torch-free).

A ``windowed`` model outputs, for each step of a window, the pose change since the window's
first step. Windows **overlap by one step** (starts ``0, W-1, 2(W-1), ...``: each window
re-reads the previous window's last frame as its first step), so chaining them leaves no
unobserved step between two windows: ``p[s + k] = p[s] * out_s[k]`` (SE(2) composition).
The streaming estimator (:class:`estimators.dgml.DGMLEstimator`) emits the same windows as
measurements; the experiments' predictor chains them here.
"""

from __future__ import annotations

import numpy as np

from fusion import se2


def overlapping_windows(length: int, window: int) -> list[tuple[int, int]]:
    """``(start, end)`` index ranges (end exclusive) of the windows over ``length`` steps,
    overlapping by one step; ``window`` < 2 degenerates to steps of 1."""
    step = max(window - 1, 1)
    return [(s, min(s + window, length)) for s in range(0, max(length - 1, 1), step)]


def chain_window(changes: np.ndarray, start: int, out: np.ndarray) -> None:
    """Write ``changes[start:start + len(out)] = changes[start] * out`` in place.

    ``changes`` (T, 3) mm/mm/rad, changes since step 0 (``changes[start]`` already known);
    ``out`` (L, 3) the window's outputs, changes since its first step ``start``."""
    changes[start:start + len(out)] = se2.compose(changes[start][None, :], out)
