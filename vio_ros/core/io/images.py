"""
Image message buffers -> grey uint8 arrays.

Raw buffers (sensor_msgs/Image layout) by numpy only; compressed ones (sensor_msgs/
CompressedImage: JPEG, PNG, as image_transport's ``compressed`` writes them) by OpenCV.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

_BYTES = {"mono8": (1, 1), "mono16": (1, 2), "rgb8": (3, 1), "bgr8": (3, 1),
          "rgba8": (4, 1), "bgra8": (4, 1)}  # encoding -> (channels, bytes per channel)
ENCODINGS = tuple(_BYTES)


class ImageError(ValueError):
    """A buffer that is not a usable image; ``field`` names the message field at fault."""

    def __init__(self, field: str, problem: str) -> None:
        self.field, self.problem = field, problem
        super().__init__(f"{field}: {problem}")


def decode_grey(encoding: str, height: int, width: int, step: int, data: Any,
                is_bigendian: bool = False, mono16_bits: int = 16) -> NDArray[np.uint8]:
    """
    Convert one image buffer to a grey (H, W) uint8 array.

    mono8 as is, mono16 by the top 8 of its ``mono16_bits`` significant bits (16: the high
    byte; 12 for a 12-bit camera that publishes its values unshifted in mono16, whose high byte
    alone would be 0-15: a black frame), clipped to 255; colour by ITU-R BT.601 luma. Raises
    ImageError naming the field (encoding, height/width, step, data).
    """
    if not 9 <= int(mono16_bits) <= 16:
        raise ValueError(f"mono16_bits = {mono16_bits}: 9 to 16")
    enc = encoding.lower()
    if enc not in _BYTES:
        raise ImageError("encoding", f"'{encoding}' is not one of {', '.join(ENCODINGS)}")
    h, w = int(height), int(width)
    if h <= 0 or w <= 0:
        raise ImageError("height/width", f"{w}x{h} is empty")
    channels, nbytes = _BYTES[enc]
    row = w * channels * nbytes
    step = int(step)
    if step < row:
        raise ImageError("step", f"{step} < width x pixel size = {row}")
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) \
        else data.astype(np.uint8, copy=False).ravel()
    if buf.size < step * h:
        raise ImageError("data", f"{buf.size} bytes for {h} rows of {step}")
    rows = buf[:step * h].reshape(h, step)[:, :row]
    if enc == "mono8":
        return np.ascontiguousarray(rows)
    if enc == "mono16":
        v = rows.reshape(h, w, 2).astype(np.uint16)
        v16 = (v[..., 0] << 8 | v[..., 1]) if is_bigendian else (v[..., 1] << 8 | v[..., 0])
        return np.minimum(v16 >> (int(mono16_bits) - 8), 255).astype(np.uint8)
    px = rows.reshape(h, w, channels).astype(np.float32)
    r, g, b = (px[..., 0], px[..., 1], px[..., 2]) if enc.startswith("rgb") else \
        (px[..., 2], px[..., 1], px[..., 0])
    grey = 0.299 * r + 0.587 * g + 0.114 * b  # ITU-R BT.601 luma
    return np.clip(grey + 0.5, 0, 255).astype(np.uint8)


def decode_compressed_grey(data: Any) -> NDArray[np.uint8]:
    """
    Decode a compressed image buffer (sensor_msgs/CompressedImage ``data``) to grey (H, W) uint8.

    JPEG, PNG and the other formats OpenCV reads; the ``format`` field is not needed, the type
    is in the bytes (a 16-bit PNG is taken by its high byte, as mono16 is). Raises ImageError
    naming ``data`` when the bytes do not decode.
    """
    if isinstance(data, np.ndarray):
        buf = np.ascontiguousarray(data, dtype=np.uint8).ravel()
    else:
        try:  # bytes, array.array('B') (rclpy's uint8[]): no copy
            buf = np.frombuffer(data, dtype=np.uint8)
        except TypeError:  # a list of ints
            buf = np.asarray(data, dtype=np.uint8).ravel()
    if buf.size == 0:
        raise ImageError("data", "empty")
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # bad bytes: ours, below
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if img is None or img.size == 0:
        raise ImageError("data", f"{buf.size} bytes that are not a decodable compressed image")
    return np.ascontiguousarray(img, dtype=np.uint8)
