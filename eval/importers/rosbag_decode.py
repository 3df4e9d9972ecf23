"""Image messages of a bag decoded into the importer's frames (``sensor_msgs/Image`` and
``CompressedImage``); the one decoding of the bag import and the bag streaming source.
Problems raise :class:`StreamError` (the importer adds bag and topic to the message).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common import preprocess

RAW_ENCODINGS = {  # encoding -> (dtype, channels, order of colour channels)
    "mono8": ("u1", 1, ""), "8UC1": ("u1", 1, ""), "mono16": ("u2", 1, ""),
    "16UC1": ("u2", 1, ""), "rgb8": ("u1", 3, "rgb"), "bgr8": ("u1", 3, "bgr"),
    "8UC3": ("u1", 3, "bgr"), "rgba8": ("u1", 4, "rgb"), "bgra8": ("u1", 4, "bgr"),
    "rgb16": ("u2", 3, "rgb"), "bgr16": ("u2", 3, "bgr"),
}


class StreamError(ValueError):
    """A message or stream is unusable (encoding, size, missing joint, broken TF chain)."""


def _to_8bit(img: np.ndarray) -> np.ndarray:
    # 16-bit frames keep their 8 most significant bits: a fixed map, the same for every frame
    return (img >> 8).astype(np.uint8) if img.dtype != np.uint8 else img


def decode_raw(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` -> (H, W) uint8 or (H, W, 3) RGB uint8."""
    enc = str(msg.encoding)
    if enc not in RAW_ENCODINGS:
        raise StreamError(f"image encoding {enc!r} not supported (expected one of "
                          f"{', '.join(RAW_ENCODINGS)})")
    kind, ch, order = RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * ch * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h < 1 or w < 1 or step < row or data.size < step * h:
        raise StreamError(f"image {h}x{w} {enc} with step {step} does not fit its "
                          f"{data.size} bytes of data")
    img = data[: step * h].reshape(h, step)[:, :row].copy().view(dtype).reshape(h, w, ch)
    img = _to_8bit(img.astype(dtype.newbyteorder("=")))
    if ch == 1:
        return img[..., 0]
    img = img[..., :3]
    return img[..., ::-1].copy() if order == "bgr" else img


def decode_compressed(msg: Any) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (jpeg, png) -> (H, W) uint8 or (H, W, 3) RGB uint8."""
    import cv2

    from eval.bounds import BoundError, image_size
    from common.bounds import exceeded

    data = np.asarray(msg.data, dtype=np.uint8)
    size = image_size(data[: 1 << 16].tobytes())
    too_big = size and exceeded("max_image_pixels", float(size[0]) * size[1],
                                field=f"compressed image of {size[0]}x{size[1]}")
    if too_big:
        raise BoundError(too_big)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StreamError(f"cannot decode compressed image (format {msg.format!r})")
    img = _to_8bit(img)
    if img.ndim == 3 and img.shape[2] == 1:
        return img[..., 0]
    if img.ndim == 3:
        return img[..., 2::-1].copy()  # OpenCV decodes BGR(A)
    return img


def decode_frame(msg: Any, msgtype: str, *, size: tuple[int, int], channels: int
                 ) -> tuple[np.ndarray, tuple[int, ...]]:
    """An image message as the importer's frame (gray, or RGB when ``channels`` is 3, resized
    to ``size`` (H, W)) and the recorded shape; the one decoding of import and streaming."""
    img = decode_compressed(msg) if msgtype.endswith("CompressedImage") else decode_raw(msg)
    shape = img.shape
    if channels == 1:
        img = preprocess.to_gray(img)
    elif img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return preprocess.resize(img[None], tuple(size))[0], shape
