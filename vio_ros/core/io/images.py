"""Raw image buffers (sensor_msgs/Image layout) -> grey uint8 arrays, numpy only."""

from __future__ import annotations

from typing import Any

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
                is_bigendian: bool = False) -> NDArray[np.uint8]:
    """
    Convert one image buffer to a grey (H, W) uint8 array.

    mono8 as is, mono16 by its high byte, colour by ITU-R BT.601 luma. Raises ImageError naming
    the field (encoding, height/width, step, data).
    """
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
        return (v16 >> 8).astype(np.uint8)
    px = rows.reshape(h, w, channels).astype(np.float32)
    r, g, b = (px[..., 0], px[..., 1], px[..., 2]) if enc.startswith("rgb") else \
        (px[..., 2], px[..., 1], px[..., 0])
    grey = 0.299 * r + 0.587 * g + 0.114 * b  # ITU-R BT.601 luma
    return np.clip(grey + 0.5, 0, 255).astype(np.uint8)
