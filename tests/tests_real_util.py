"""Helpers of the real-data tests: the results folder and the GelSight Mini videos."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def results_dir() -> Path:
    """``out/real`` under the repository (git-ignored): plots and JSON of the real-data checks."""
    path = REPO / "out" / "real"
    path.mkdir(parents=True, exist_ok=True)
    return path


def read_video(path: Path, size_wh: tuple[int, int] = (160, 120)) -> np.ndarray:
    """(T, H, W, 3) uint8 RGB frames of a video, resized with area filtering."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.resize(f[..., ::-1], size_wh, interpolation=cv2.INTER_AREA))
    cap.release()
    return np.stack(frames)


def mini_sensor(width: int = 160, height: int = 120, mm_per_px: float = 0.12) -> dict:
    """GelSight Mini at 160x120 (about 19 x 14 mm of gel): image axes along hand axes."""
    s = mm_per_px
    return {"tactile": {"height": height, "width": width, "channels": 3, "mm_per_px": s,
                        "hand_from_image": [[s, 0.0, -s * (width - 1) / 2], [0.0, s, -s * (height - 1) / 2]],
                        "markers": True}}
