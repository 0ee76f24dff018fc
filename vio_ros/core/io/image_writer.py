"""
Image files written on a thread of their own (OpenCV encodes with the interpreter lock released).

The simulators render the next frame while the last one is encoded and written.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray


class ImageWriter:
    """
    Write images (any format ``cv2.imwrite`` knows by the suffix) on a background thread.

    At most ``depth`` images wait; the first write that fails is raised as ``OSError`` naming
    the file, by the next :meth:`put` or at the end of the ``with`` block.
    """

    def __init__(self, depth: int = 4) -> None:
        self._q: queue.Queue[tuple[Path, NDArray[np.uint8]] | None] = queue.Queue(depth)
        self._error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name="vio_ros_image_writer",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (item := self._q.get()) is not None:
            path, img = item
            if self._error is not None:
                continue  # drain: the caller stops at its next put
            try:
                if not cv2.imwrite(str(path), img):
                    self._error = OSError(f"cannot write {path}")
            except Exception as exc:  # e.g. cv2.error for a suffix it cannot encode
                self._error = OSError(f"cannot write {path}: {exc}")

    def put(self, path: Path, img: NDArray[np.uint8]) -> None:
        """Queue ``img`` for ``path``; raise the first failed write's error."""
        while True:
            if self._error is not None:
                raise self._error
            if not self._thread.is_alive():  # never wait on a writer that is gone
                raise OSError(f"cannot write {path}: the image writer thread ended")
            try:
                self._q.put((path, img), timeout=0.5)
                return
            except queue.Full:
                continue

    def __enter__(self) -> ImageWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self._q.put(None)
        self._thread.join()
        if self._error is not None and exc[0] is None:
            raise self._error
