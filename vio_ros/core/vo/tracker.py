"""
The VO's frame-to-frame feature tracking: pyramidal KLT with a forward-backward check.

:class:`KltTracker` moves raw pixels from one grey frame into the next, starting from a
prediction (the VO's: the gyro's or the constant-velocity rotation as an infinite homography,
and the projection of a track's map point with the predicted pose). A track survives when KLT
converges, comes back within ``klt_max_fb_error_px`` of its start when tracked back, and stays
inside the image.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.options import VoOptions

Array = NDArray[Any]


class KltTracker:
    """Forward-backward pyramidal Lucas-Kanade (OpenCV's, on both cores)."""

    def __init__(self, options: VoOptions) -> None:
        """Set the window, levels and check from ``options`` (``klt_*``)."""
        self.options = options
        self._win = (options.klt_window_px, options.klt_window_px)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)

    def track(self, prev: NDArray[np.uint8], image: NDArray[np.uint8], raw: NDArray[np.float32],
              guess: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """
        Track raw pixels ``raw`` (N, 2) of ``prev`` into ``image``, starting at ``guess`` (N, 2).

        Returns the new pixels (N, 2) float32 and which tracks survived (N,) bool.
        """
        o = self.options
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(
            prev, image, raw.reshape(-1, 1, 2), guess.reshape(-1, 1, 2).copy(),
            winSize=self._win, maxLevel=o.klt_levels, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            criteria=self._criteria)
        nxt = nxt.reshape(-1, 2)
        ok = status.ravel().astype(bool) & np.all(np.isfinite(nxt), axis=1)
        if o.klt_max_fb_error_px > 0 and np.any(ok):
            # forward-backward check: a track that does not come back to where it started slid
            # along an edge, onto a leaf or a moving object (it would poison the map). Over
            # ``klt_back_levels``: all of them by default (see the option).
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(
                image, prev, nxt[ok].reshape(-1, 1, 2).astype(np.float32),
                raw[ok].reshape(-1, 1, 2).copy(), winSize=self._win,
                maxLevel=o.klt_back_levels, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                criteria=self._criteria)
            fb = np.linalg.norm(back.reshape(-1, 2) - raw[ok], axis=1)
            idx = np.nonzero(ok)[0]
            ok[idx] = st_b.ravel().astype(bool) & (fb < o.klt_max_fb_error_px)
        h, w = image.shape[:2]
        ok &= (nxt[:, 0] >= 0) & (nxt[:, 0] < w - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] < h - 1)
        return nxt.astype(np.float32), ok
