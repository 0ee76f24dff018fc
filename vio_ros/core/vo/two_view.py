"""
Two-view geometry for the VO's initialisation, with no single robust estimator to depend on.

OpenCV 5.1's USAC estimators return no model at all on real forward-motion tracks when given
pixels and K (KITTI 06, frame 0 -> 2: 345 KLT tracks, 30 px median flow; ``cv2.RANSAC`` finds
238 inliers), while the same USAC on normalised coordinates finds 241. So every estimate here is
tried with several estimators, each candidate is re-scored with one error (the Sampson distance
in pixels of a mean focal length), and the best is kept. An estimator that fails, raises or
returns a model of the wrong shape is just one candidate fewer. The later estimators run only
while the best model so far leaves too many pairs unexplained (:class:`PendingModel`: the VO's
essential matrix stops at ``init_accept_inlier_ratio`` of them; its homography once its answer
can no longer change, see :mod:`.initializer`), so one that silently returns nothing is always
followed by the others.

Coordinates: ``uv0``/``uv1`` are ideal (undistorted) pixels (N, 2); ``K`` (3x3) the intrinsics.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from functools import partial
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.vo.ba import reprojection_errors

Array = NDArray[Any]

# (name, cv2 method) tried in this order; the best by re-scored inliers wins
_ESTIMATORS: tuple[tuple[str, int], ...] = (
    ("usac_normalized", cv2.USAC_MAGSAC),
    ("ransac", cv2.RANSAC),
    ("lmeds", cv2.LMEDS),
)


@dataclass
class TwoViewModel:
    """A robust two-view estimate: the model (3x3), its inliers (N,) bool, the estimator."""

    M: Array
    inliers: NDArray[np.bool_]
    method: str

    @property
    def count(self) -> int:
        """Return the number of inliers."""
        return int(self.inliers.sum())


def normalize(uv: Array, K: Array) -> Array:
    """Ideal pixels (N, 2) -> normalised image coordinates (N, 2) (z = 1)."""
    return (np.asarray(uv, dtype=np.float64) - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def sampson_px(E: Array, n0: Array, n1: Array, f: float) -> Array:
    """Sampson distance (N,) [px] of normalised pairs to the epipolar geometry of E (x1' E x0)."""
    x0 = np.hstack([n0, np.ones((len(n0), 1))])
    x1 = np.hstack([n1, np.ones((len(n1), 1))])
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.sum(x1 * Ex0, axis=1) ** 2
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    return np.asarray(f * np.sqrt(num / np.maximum(den, 1e-30)), dtype=np.float64)


def homography_error_px(H: Array, uv0: Array, uv1: Array) -> Array:
    """Symmetric transfer error (N,) [px] of the pairs under the homography H (uv1 ~ H uv0)."""
    def transfer(M: Array, a: Array) -> Array:
        p = np.hstack([a, np.ones((len(a), 1))]) @ M.T
        w = np.where(np.abs(p[:, 2:3]) < 1e-12, 1e-12, p[:, 2:3])
        return np.asarray(p[:, :2] / w, dtype=np.float64)

    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full(len(uv0), np.inf)
    e = (np.linalg.norm(transfer(H, uv0) - uv1, axis=1)
         + np.linalg.norm(transfer(Hi, uv1) - uv0, axis=1))
    return np.asarray(0.5 * e, dtype=np.float64)


def _models(M: Any) -> list[Array]:
    """Split OpenCV's answer (None, 3x3, or several 3x3 stacked) into 3x3 finite models."""
    if M is None:
        return []
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2 or M.shape[1] != 3 or M.shape[0] % 3 or M.shape[0] == 0:
        return []
    return [m for m in np.split(M, M.shape[0] // 3) if np.all(np.isfinite(m))]


class PendingModel:
    """
    Hold a two-view estimate's robust estimators: :meth:`best` runs and scores them in order.

    They are tried in order until one's model explains ``enough`` of the pairs (every pair by
    default): a later estimator could add at most the pairs left over. The first runs in the
    caller's thread; when it falls short, the others run side by side on the pool when given
    (OpenCV releases the GIL), else one after the other. They are read in the same order with the
    same stop, so the answer is the same either way.
    """

    def __init__(self, runs: list[tuple[str, Callable[[], Any]]],
                 inliers: Callable[[Array], NDArray[np.bool_]], n: int, min_inliers: int,
                 pool: Executor | None, enough: int | None = None) -> None:
        """
        Keep the runs: ``runs`` (name, estimator call), ``inliers`` (a model -> (n,) bool).

        ``enough``: the inlier count at which the later estimators are not run (default ``n``).
        """
        self._runs = runs
        self._inliers = inliers
        self._n, self._min = n, min_inliers
        self._enough = n if enough is None else int(enough)
        self._pool = pool
        self._later: list[Future[Any]] = []  # the estimators after the first, on the pool

    def best(self) -> TwoViewModel | None:
        """Return the model with the most inliers (at least ``min_inliers``), or None."""
        best: TwoViewModel | None = None
        for k, (name, _) in enumerate(self._runs):
            try:
                answer = self._result(k)
            except cv2.error:
                continue
            for m in _models(answer[0]):
                inl = self._inliers(m)
                count = int(inl.sum())
                if count >= self._min and (best is None or count > best.count):
                    best = TwoViewModel(m, inl, name)
            if best is not None and best.count >= self._enough:
                break  # the pairs left over could not make a later estimator's model better
        for f in self._later:
            f.cancel()  # those not started yet: their answer is not needed
        return best

    def _result(self, k: int) -> Any:
        """Estimator ``k``'s answer; asked for the second, the rest start side by side."""
        if k == 0 or self._pool is None:
            return self._runs[k][1]()
        if not self._later:
            self._later = [self._pool.submit(f) for _, f in self._runs[1:]]
        return self._later[k - 1].result()


def start_essential(uv0: Array, uv1: Array, K: Array, threshold_px: float,
                    prob: float = 0.999, pool: Executor | None = None,
                    enough_ratio: float = 1.0) -> PendingModel | None:
    """
    Set up :func:`find_essential`'s estimators; None: too few pairs.

    ``pool``: see :class:`PendingModel`.

    ``enough_ratio``: a model with inliers of at least this fraction of the pairs ends the search
    (1: every estimator runs unless one explains every pair).
    """
    if len(uv0) < 8:
        return None
    f = 0.5 * float(K[0, 0] + K[1, 1])
    n0, n1 = normalize(uv0, K), normalize(uv1, K)
    runs: list[tuple[str, Callable[[], Any]]] = [
        (name, partial(_essential, n0, n1, method, prob, threshold_px / f))
        for name, method in _ESTIMATORS]
    return PendingModel(runs, lambda m: sampson_px(m, n0, n1, f) < threshold_px, len(uv0), 5,
                        pool, math.ceil(enough_ratio * len(uv0)))


def _essential(n0: Array, n1: Array, method: int, prob: float, threshold: float) -> Any:
    return cv2.findEssentialMat(n0, n1, np.eye(3), method=method, prob=prob,
                                threshold=threshold)


def find_essential(uv0: Array, uv1: Array, K: Array, threshold_px: float,
                   prob: float = 0.999, pool: Executor | None = None,
                   enough_ratio: float = 1.0) -> TwoViewModel | None:
    """
    Find the essential matrix (x1' E x0 = 0, normalised coordinates) with the most inliers.

    The estimators of ``_ESTIMATORS`` run in turn on normalised coordinates until a model
    explains ``enough_ratio`` of the pairs (1: every estimator runs unless one explains every
    pair); each model is re-scored by its Sampson distance under ``threshold_px`` (pixels of
    the mean focal length). None if no estimator gave a model with 5 or more inliers.
    ``pool``: see :class:`PendingModel`.
    """
    pending = start_essential(uv0, uv1, K, threshold_px, prob, pool, enough_ratio)
    return None if pending is None else pending.best()


def start_homography(uv0: Array, uv1: Array, threshold_px: float,
                     pool: Executor | None = None,
                     enough: int | None = None) -> PendingModel | None:
    """
    Set up :func:`find_homography`'s estimators; None: too few pairs.

    ``pool``: see :class:`PendingModel`. ``enough``: a model with this many inliers ends the
    search (default: every pair).
    """
    if len(uv0) < 4:
        return None
    runs: list[tuple[str, Callable[[], Any]]] = [
        (name, partial(cv2.findHomography, uv0, uv1, method, threshold_px))
        for name, method in (("usac", cv2.USAC_MAGSAC), ("ransac", cv2.RANSAC),
                             ("lmeds", cv2.LMEDS))]
    return PendingModel(runs, lambda m: homography_error_px(m, uv0, uv1) < threshold_px,
                        len(uv0), 0, pool, enough)


def find_homography(uv0: Array, uv1: Array, threshold_px: float,
                    pool: Executor | None = None) -> TwoViewModel | None:
    """Find the pixel homography (uv1 ~ H uv0) with the most inliers over several estimators."""
    pending = start_homography(uv0, uv1, threshold_px, pool)
    return None if pending is None else pending.best()


def recover_pose(E: Array, uv0: Array, uv1: Array, K: Array,
                 inliers: NDArray[np.bool_]) -> tuple[Array, Array, NDArray[np.bool_]]:
    """
    Decompose E into the pose with the most points in front of both cameras.

    Returns ``R_10`` (3x3), unit ``t_10`` (3,) (x1 = R x0 + t) and the inliers that pass the
    cheirality test (N,) bool.
    """
    n0, n1 = normalize(uv0, K), normalize(uv1, K)
    mask = inliers.astype(np.uint8).reshape(-1, 1) * 255
    _, R, t, m = cv2.recoverPose(E, n0, n1, np.eye(3), mask=mask)
    t = np.asarray(t, dtype=np.float64).ravel()
    t = t / max(float(np.linalg.norm(t)), 1e-12)
    return np.asarray(R, dtype=np.float64), t, m.ravel() > 0


def triangulate(K: Array, R0: Array, t0: Array, uv0: Array, R1: Array, t1: Array, uv1: Array,
                max_reprojection_px: float,
                min_angle_deg: float) -> tuple[Array, NDArray[np.bool_], Array]:
    """
    Linear triangulation of ideal-pixel pairs seen from two poses ``T_CV = (R, t)``.

    Returns the points in V (N, 3), the checks passed (N,) bool (in front of both cameras,
    reprojection error under ``max_reprojection_px`` in both, parallax angle at least
    ``min_angle_deg``, finite) and the parallax angle [deg] (N,).
    """
    P0 = K @ np.hstack([R0, t0.reshape(3, 1)])
    P1 = K @ np.hstack([R1, t1.reshape(3, 1)])
    Xh = cv2.triangulatePoints(P0, P1, uv0.T.astype(np.float64), uv1.T.astype(np.float64))
    w = Xh[3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    X = np.asarray((Xh[:3] / w).T, dtype=np.float64)
    z0 = X @ R0[2] + t0[2]
    z1 = X @ R1[2] + t1[2]
    one = np.zeros(len(X), np.int64)
    idx = np.arange(len(X))
    e0 = reprojection_errors(R0[None], t0[None], X, one, idx, uv0, K)
    e1 = reprojection_errors(R1[None], t1[None], X, one, idx, uv1, K)
    d0 = X - (-R0.T @ t0)
    d1 = X - (-R1.T @ t1)
    cosang = np.sum(d0 * d1, axis=1) / np.maximum(
        np.linalg.norm(d0, axis=1) * np.linalg.norm(d1, axis=1), 1e-12)
    angle = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    good = ((z0 > 0) & (z1 > 0) & (e0 < max_reprojection_px) & (e1 < max_reprojection_px)
            & (angle >= min_angle_deg) & np.all(np.isfinite(X), axis=1))
    return X, good, angle
