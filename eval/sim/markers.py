"""Printed gel markers: the dot grid and its drawing, shared by every tactile renderer.

Both the ``shader`` renderer (:mod:`eval.sim.tactile`) and the ``taxim`` backend
(:mod:`eval.sim.taxim_backend`) draw markers the same way; keeping them here lets the two
renderers depend on this module instead of on each other.
"""

from __future__ import annotations

import cv2
import numpy as np


def marker_grid(height: int, width: int) -> np.ndarray:
    """(N, 2) float32 pixel centres (u, v) of the printed marker grid."""
    step = max(8, width // 8)
    ys, xs = np.mgrid[step // 2:height:step, step // 2:width:step]
    return np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float32)


def draw_markers(img: np.ndarray, markers: np.ndarray, contact: np.ndarray, shift_px: np.ndarray,
                 *, value: float = 30.0) -> np.ndarray:
    """Dark dots printed on the gel, displaced by ``shift_px`` (2,) where ``contact`` (H, W) is 1.
    ``img`` (H, W, C) float32 is drawn into and returned."""
    r = max(1, int(round(0.02 * img.shape[1])))
    for x, y in markers:
        c = contact[int(y), int(x)]
        cv2.circle(img, (int(round(x + c * shift_px[0])), int(round(y + c * shift_px[1]))), r,
                   (value,) * img.shape[-1], -1, lineType=cv2.LINE_AA)
    return img
