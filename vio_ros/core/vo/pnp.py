"""
The camera pose from map points and their pixels: PnP RANSAC, then a motion-only refinement.

Used by the VO's tracking (every frame) and by the search for a lost map (:mod:`.relocalizer`).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.vo import ba

Array = NDArray[Any]


def solve_pnp(X: Array, uv: Array, K: Array, R0: Array, t0: Array, threshold_px: float,
              min_inliers: int, iterations: int) -> tuple[Array, Array, NDArray[np.bool_]] | None:
    """
    Return the pose ``T_CV`` (R (3, 3), t (3,)) of a camera that sees ``X`` (N, 3) at ``uv``.

    ``uv`` (N, 2): ideal pixels (camera ``K``, no distortion); (``R0``, ``t0``): the starting
    pose. RANSAC over ``iterations`` draws with the inlier threshold ``threshold_px`` [px], then
    Levenberg-Marquardt on its inliers. Also returns which points reproject within the threshold
    under the refined pose (N,). None when RANSAC fails or fewer than ``min_inliers`` remain at
    either stage.
    """
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X, uv, K, None, cv2.Rodrigues(R0)[0], t0.reshape(3, 1).copy(),
        useExtrinsicGuess=True, iterationsCount=iterations, reprojectionError=threshold_px,
        confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec)
    R = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
    t = np.asarray(tvec, dtype=np.float64).ravel()
    err = ba.reprojection_errors(R[None], t[None], X, np.zeros(len(X), np.int64),
                                 np.arange(len(X)), uv, K)
    good = np.asarray(err < threshold_px, dtype=bool)
    if np.count_nonzero(good) < min_inliers:
        return None
    return R, t, good
