"""
The VO's two-view initialisation: when and from what a new map starts.

A reference frame's features are tracked by KLT; at every frame the :class:`Initializer` checks
the tracks against the reference:

1. enough parallax: the median flow after removing the rotation since the reference (the gyro's,
   when given) is at least ``init_min_parallax_px``;
2. an essential matrix from several robust estimators (:func:`two_view.find_essential`: no
   dependence on one that can silently return nothing; the later ones run only while the best
   so far explains less than ``init_accept_inlier_ratio`` of the tracks);
3. not a homography: while a homography explains the tracks nearly as well (pure rotation, a
   planar scene, low parallax), the two-view depths are unreliable, so it waits. The homography
   is estimated only when it can decide: when the essential matrix explains so many tracks that
   even a homography of all of them would stay under ``init_max_homography_ratio``, it is not,
   and its estimators stop once it explains enough tracks to make the VO wait;
4. the decomposition with the most points in front, triangulated with reprojection and parallax
   checks: at least ``init_min_points`` points with a median angle of ``init_min_angle_deg``.

The baseline between the two frames is one VO unit. Every attempt is recorded in
:attr:`Initializer.last` (what the VO sees, for diagnostics: tracks, flow, inliers and why it
waits).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.options import VoOptions
from vio_ros.core.threads import HelperThreads
from vio_ros.core.vo import two_view

Array = NDArray[Any]


@dataclass
class InitAttempt:
    """One initialisation attempt, as the VO saw it."""

    frames: int = 0  # frames since the reference
    tracks: int = 0  # tracks alive since the reference
    flow_px: float = 0.0  # median rotation-compensated flow [px]
    essential_inliers: int = 0
    homography_ratio: float = 0.0  # S_H / (S_H + S_E); not estimated: its bound [-]
    homography_estimated: bool = False  # False: not needed (see the module docstring)
    points: int = 0  # triangulated points that passed the checks
    median_angle_deg: float = 0.0
    reason: str = "no reference"  # "ok" or why it waits


@dataclass
class TwoViewMap:
    """A successful initialisation: ``x1 = R x0 + t`` (|t| = 1 VO unit), points in frame 0."""

    R: Array  # (3, 3) R_{C1 C0}
    t: Array  # (3,)
    rows: NDArray[np.int64]  # rows of the track arrays that got a point
    X: Array  # (n, 3) those points in the reference camera frame [VO units]


def homography_ratio(n_h: int, n_e: int) -> float:
    """Return S_H / (S_H + S_E) of ``n_h`` homography and ``n_e`` essential inliers."""
    return n_h / max(n_e + n_h, 1)


def waiting_count(n_e: int, max_ratio: float) -> int:
    """Return the fewest homography inliers whose :func:`homography_ratio` exceeds ``max_ratio``."""
    m = int(max_ratio * n_e / max(1.0 - max_ratio, 1e-12))
    while m > 0 and homography_ratio(m - 1, n_e) > max_ratio:
        m -= 1
    while homography_ratio(m, n_e) <= max_ratio:
        m += 1
    return m


class Initializer:
    """Decides, frame by frame, whether the tracks since the reference start a map."""

    def __init__(self, K: Array, options: VoOptions,
                 helpers: HelperThreads | None = None) -> None:
        """
        Set up for intrinsics ``K`` (3x3).

        ``helpers``: an estimate's later estimators run side by side on their pool (the same
        answers); None or no pool: one after the other.
        """
        self.K = np.asarray(K, dtype=np.float64)
        self.options = options
        self._helpers = helpers
        self.frames = 0
        self.ref_t_ns = 0
        self._R_cur_ref = np.eye(3)  # the rotation since the reference (gyro prior)
        self.last = InitAttempt()

    def restart(self, t_ns: int) -> None:
        """Start a new reference frame at ``t_ns`` [ns]."""
        self.frames = 0
        self.ref_t_ns = t_ns
        self._R_cur_ref = np.eye(3)

    @property
    def expired(self) -> bool:
        """
        Tell whether to start a new reference.

        Yes when ``init_max_frames`` attempts failed for another reason than too little
        parallax.

        While the parallax is still growing (a standstill, or a vehicle that starts slowly) the
        reference is kept: a new one would throw away the baseline gathered so far (a car at
        5 m/s mean in a 30 m wide street needs about 2 s of it). Tracks that leave the image end
        a reference anyway (fewer than ``init_min_points``).
        """
        return (self.frames > self.options.init_max_frames
                and self.last.reason != "too little parallax")

    def step(self, uv0: Array, uv1: Array, R_cur_prev: Array | None) -> TwoViewMap | None:
        """
        Try the tracks of one more frame: reference pixels ``uv0`` and current ``uv1`` (N, 2).

        ``R_cur_prev`` (3x3): the gyro's rotation of the previous camera frame in the current
        one, or None. Returns the map, or None (the reason in :attr:`last`).
        """
        o = self.options
        self.frames += 1
        if R_cur_prev is not None:
            self._R_cur_ref = R_cur_prev @ self._R_cur_ref
        a = self.last = InitAttempt(self.frames, len(uv0))
        if len(uv0) < o.init_min_points:
            a.reason = "too few tracks"
            return None
        Hr = self.K @ self._R_cur_ref @ np.linalg.inv(self.K)
        uv0_rot = cv2.perspectiveTransform(uv0.reshape(-1, 1, 2), Hr).reshape(-1, 2)
        a.flow_px = float(np.median(np.linalg.norm(uv1 - uv0_rot, axis=1)))
        if a.flow_px < o.init_min_parallax_px:
            a.reason = "too little parallax"
            return None
        thr = o.ransac_threshold_px
        pool = None if self._helpers is None else self._helpers.pool()
        pending_e = two_view.start_essential(uv0, uv1, self.K, thr, pool=pool,
                                             enough_ratio=o.init_accept_inlier_ratio)
        ess = None if pending_e is None else pending_e.best()
        if ess is None:
            a.reason = "no essential matrix"
            return None
        a.essential_inliers = ess.count
        r_max = o.init_max_homography_ratio
        # even a homography of every track would not make it wait: not estimated, the bound kept
        a.homography_ratio = homography_ratio(len(uv0), ess.count)
        if a.homography_ratio > r_max:
            # its search stops once the homography makes it wait (more cannot change that)
            pending_h = two_view.start_homography(uv0, uv1, thr, pool,
                                                  waiting_count(ess.count, r_max))
            hom = None if pending_h is None else pending_h.best()
            a.homography_estimated = True
            a.homography_ratio = homography_ratio(hom.count if hom is not None else 0, ess.count)
        if a.homography_ratio > r_max:
            a.reason = "a homography explains the tracks (rotation, plane or low parallax)"
            return None
        R, t, front = two_view.recover_pose(ess.M, uv0, uv1, self.K, ess.inliers)
        inl = np.nonzero(front)[0]
        # a point of the first map needs the parallax the median needs, no more: a stricter
        # triangulation_min_angle_deg (long drives) applies to the points mapped later
        X, good, angle = two_view.triangulate(self.K, np.eye(3), np.zeros(3), uv0[inl], R, t,
                                              uv1[inl], o.max_reprojection_px,
                                              min(o.triangulation_min_angle_deg,
                                                  o.init_min_angle_deg))
        a.points = int(good.sum())
        a.median_angle_deg = float(np.median(angle[good])) if a.points else 0.0
        if a.points < o.init_min_points:
            a.reason = "too few triangulated points"
            return None
        if a.median_angle_deg < o.init_min_angle_deg:
            a.reason = "triangulation angles too small"
            return None
        a.reason = "ok"
        return TwoViewMap(R, t, inl[good], X[good])
