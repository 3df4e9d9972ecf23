"""Video files as frame sources of the folder importer (:mod:`eval.importers.folder`).

A grasp folder may hold a stream as one video file ``<stream name>.<avi|mp4|mkv|mov|m4v|webm>``
instead of numbered images (e.g. the two GelSight Mini fingers ``camera_0.avi`` and
``camera_2.avi``). The video is opened with ``cv2.VideoCapture``: its frame count, rate and size
come from the container (:func:`probe`, which also decodes the first frame), and the frames are
decoded one by one as the importer resizes them (:func:`frames`), so memory holds the resized
output, never the full-resolution video. Frame ``k`` of a video has frame number ``k``.

A file OpenCV cannot open, one that declares no frames or no rate, or one that decodes fewer
frames than its container declares is refused with one line naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from eval.errors import EvalError

#: file endings read as videos (lower case; matched case-insensitively)
VIDEO_EXTENSIONS = (".avi", ".mp4", ".mkv", ".mov", ".m4v", ".webm")


class VideoError(EvalError):
    """A video file cannot be read as a frame source (the message names the file)."""


def is_video(name: str) -> bool:
    """Whether a file name ends in one of :data:`VIDEO_EXTENSIONS`."""
    return name.lower().endswith(VIDEO_EXTENSIONS)


@dataclass(frozen=True)
class VideoSource:
    """One video stream: ``frames`` frames of ``height`` x ``width`` pixels at ``fps`` Hz, as the
    container declares them (the first frame decoded to check)."""

    path: Path
    frames: int
    fps: float
    height: int
    width: int


def _open(path: Path):  # -> cv2.VideoCapture
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise VideoError(f"{path}: not a readable video (OpenCV cannot open it)")
    return cap


def probe(path: Path) -> VideoSource:
    """The container's frame count, rate and size of ``path``, its first frame decoded."""
    import cv2

    from eval.bounds import check

    cap = _open(path)
    try:
        n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        ok, first = cap.read()
    finally:
        cap.release()
    if not ok or first is None:
        raise VideoError(f"{path}: not a readable video (no frame decodes)")
    if n < 1:
        raise VideoError(f"{path}: the container declares {n} frames; expected a frame count >= 1")
    if not np.isfinite(fps) or fps <= 0:
        raise VideoError(f"{path}: the container declares a frame rate of {fps}; give --rate-hz")
    h, w = first.shape[:2]
    check("max_image_pixels", float(h) * float(w), field=f"{path}: video frame")
    return VideoSource(path=Path(path), frames=n, fps=fps, height=int(h), width=int(w))


def frames(source: VideoSource) -> Iterator[np.ndarray]:
    """The (H, W, 3) uint8 RGB frames of ``source`` in order, decoded one at a time; raises
    :class:`VideoError` when fewer than ``source.frames`` decode or a frame changes size."""
    import cv2

    cap = _open(source.path)
    try:
        for k in range(source.frames):
            ok, img = cap.read()
            if not ok or img is None:
                raise VideoError(f"{source.path}: decoded {k} of the {source.frames} frames the "
                                 f"container declares (truncated or damaged file)")
            if img.shape[:2] != (source.height, source.width):
                raise VideoError(f"{source.path}: frame {k} is {img.shape[1]}x{img.shape[0]}, the "
                                 f"first is {source.width}x{source.height}")
            img = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=-1)
            yield cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def grasp_rate(folder: Path, streams: Iterable[Any], rate_hz: float | None, *, default: float) -> float:
    """``rate_hz`` when given, else the common container rate of the :class:`VideoSource` among
    ``streams`` (all must agree), else ``default`` (numbered images carry no rate)."""
    from eval.bounds import check

    if rate_hz is not None:
        return float(rate_hz)
    fps = {s.path.name: s.fps for s in streams if isinstance(s, VideoSource)}
    if not fps:
        return float(default)
    if max(fps.values()) - min(fps.values()) > 1e-6 * max(fps.values()):
        raise VideoError(f"{folder}: the videos declare different frame rates {fps}; give --rate-hz")
    rate = next(iter(fps.values()))
    check("max_rate_hz", rate, field=f"{folder}: video frame rate")
    return rate
