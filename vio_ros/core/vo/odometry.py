"""
Monocular visual odometry: ORB features tracked by KLT against a local map of 3-D points.

Pipeline per frame (in the caller's thread; a keyframe's FAST corners and an initialisation's
robust estimators may run on helper threads meanwhile, ``helper_threads``, with the same result):

1. KLT tracks the features of the previous frame; the prediction uses the
   gyro rotation prior when given, else a constant-velocity model.
2. Initialising: two-view geometry against a reference frame once the rotation-compensated flow is
   large enough: the essential matrix from several robust estimators, the best kept
   (:mod:`.two_view`: no single one may silently return nothing), a homography check that waits
   while a homography explains the matches as well (pure rotation, planar or low parallax),
   triangulation with cheirality, reprojection and parallax checks. The unit of the map is set
   here, once: the baseline of the two initial frames is one VO unit.
3. Tracking: PnP with RANSAC on tracks with map points, then motion-only Levenberg-Marquardt.
   Outlier tracks are dropped.
4. Keyframes (few mapped tracks left, flow or frame count): ORB descriptors check the KLT tracks
   against their map points (drifted tracks dropped); tracks with enough parallax since their first
   keyframe are triangulated into new points; new ORB features fill the empty image regions; a local
   bundle adjustment (a bounded number of least-squares evaluations, so tracking never stalls)
   refines the window; points with large reprojection errors or no observer are culled.
5. Lost (too few PnP inliers): initialisation starts again; the next map gets a new ``map_id``
   (the fusion re-anchors the vision frame on a change). Meanwhile, for ``relocalize_max_s``, the
   lost map is kept and looked for in every frame (:mod:`.relocalizer`); found, the VO goes on in
   it with the same ``map_id`` and unit.

Frames: V is the camera frame of the first initialisation frame of the current map; poses are
``T_VC`` (camera in V) with positions in VO units.

This file is the frame loop and the keyframe decisions; the work is in its neighbours:
:mod:`.tracker` (KLT), :mod:`.initializer` and :mod:`.two_view` (the start of a map),
:mod:`.local_map` (points, the BA window, culling, retired points), :mod:`.features`,
:mod:`.ba` and :mod:`.ground`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import rot_to_quat, skew
from vio_ros.core.io.errors import DataError
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import VoOptions
from vio_ros.core.threads import HelperThreads
from vio_ros.core.vo import ba, features, ground, two_view
from vio_ros.core.vo.arrays import unique_ints
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.initializer import InitAttempt, Initializer
from vio_ros.core.vo.local_map import LocalMap
from vio_ros.core.vo.pnp import solve_pnp
from vio_ros.core.vo.relocalizer import LostMap, predict_pose, relocalize
from vio_ros.core.vo.tracker import KltTracker
from vio_ros.core.vo.tracks import GyroRotation, Keyframe, Tracks, invert

Array = NDArray[Any]  # float arrays and integer index arrays alike


class VoState(Enum):
    """Tracking state reported with every frame."""

    INITIALIZING = "initializing"
    TRACKING = "tracking"
    LOST = "lost"


@dataclass
class VoResult:
    """
    The VO's output for one frame.

    ``T_VC`` (4x4) camera pose in V (VO units) when tracking; ``covariance`` (6x6): position
    [VO units^2] then rotation [rad^2], both in V; ``inliers``: PnP inliers (or initial points);
    ``tracked``: KLT tracks alive; ``map_id`` changes with every new map.
    """

    t_ns: int
    state: VoState
    map_id: int
    T_VC: Array | None = None
    covariance: Array | None = None
    inliers: int = 0
    tracked: int = 0
    map_points: int = 0
    keyframe: bool = False
    unit_ns: tuple[int, int] | None = None  # the map's two initial frames (1 VO unit apart)

    def measurement(self) -> PoseMeasurement | None:
        """Return the pose for the filter (None unless tracking)."""
        if self.state is not VoState.TRACKING or self.T_VC is None:
            return None
        return PoseMeasurement(self.t_ns, self.T_VC[:3, 3].copy(), rot_to_quat(self.T_VC[:3, :3]),
                               R=self.covariance, map_id=self.map_id, unit_ns=self.unit_ns)


@dataclass
class VoStats:
    """Counters over the run."""

    frames: int = 0
    tracked_frames: int = 0
    keyframes: int = 0
    reinitializations: int = 0  # maps started after the first
    lost: int = 0
    relocalizations: int = 0  # lost maps found again (no new map)
    inliers_sum: int = 0
    ba_runs: int = 0
    ba_seconds: float = 0.0  # wall time in the local BA: problem, solve, culling [s]
    revived_points: int = 0  # retired map points found again at keyframes
    ground_fits: int = 0  # keyframes whose road plane was found (ground_scale)
    ground_log_correction: float = 0.0  # sum of log(rescaling) applied by ground_scale [-]

    @property
    def mean_inliers(self) -> float:
        """Mean PnP inliers over the tracked frames."""
        return self.inliers_sum / self.tracked_frames if self.tracked_frames else 0.0


class VisualOdometry:
    """Monocular VO; feed frames in stamp order with :meth:`process`."""

    def __init__(self, camera: CameraModel, options: VoOptions | None = None) -> None:
        self.camera = camera
        self.options = options or VoOptions()
        self.options.validate()
        o = self.options
        self._orb = cv2.ORB.create(nlevels=1)  # descriptors only, at the base level
        # OpenCV work that runs meanwhile (``helper_threads``; threads start on first use)
        self._helpers = HelperThreads(2 if o.helper_threads else 0, "vo-helper")
        self._corners = features.CornerDetector(o.fast_threshold, o.min_feature_distance_px,
                                                o.detect_grid_px)
        self._klt = KltTracker(o)
        self.stats = VoStats()
        self.map_id = -1
        self.state = VoState.INITIALIZING
        self._prev_img: NDArray[np.uint8] | None = None
        self._prev_t_ns: int | None = None
        self._tracks = Tracks.empty()
        self._map = LocalMap(o)
        self._frames_since_kf = 0
        self._kf_mapped = 0
        # the map points the last keyframe tracked (sorted ids) and their ideal pixels there
        self._kf_ids: NDArray[np.int64] = np.zeros(0, np.int64)
        self._kf_uvs: Array = np.zeros((0, 2))
        # the gyro's rotation since the last keyframe, R_{C_kf C_cur}, and its error
        # (ba_gyro_prior); None once a frame came without one
        self._gyro_kf: GyroRotation | None = None
        self._R_CV: Array = np.eye(3)
        self._t_CV: Array = np.zeros(3)
        self._vel: tuple[Array, Array] | None = None  # last (R, t) of T_{C_k C_{k-1}}
        # initialisation
        self._ref: Tracks | None = None
        self._init = Initializer(camera.K, o, self._helpers)
        self._valid: NDArray[np.uint8] | None = None  # where corners may be detected
        self._unit_ns: tuple[int, int] | None = None
        self._defer = False
        self._deferred: NDArray[np.uint8] | None = None
        # the next keyframe is a found map's: its tracks were just verified by PnP against the
        # map, after a gap the descriptor check was not made for (see _make_keyframe)
        self._found_keyframe = False
        self._next_track = 0
        self._lost: LostMap | None = None  # the map last lost, while it may be found again
        # the last frame tracked: image, raw pixels (N, 2) and map points (N,) of its mapped tracks
        self._last_good: tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int64]] | None \
            = None
        p = np.radians(o.ground_camera_pitch_deg)
        self._down_C = np.array([0.0, np.cos(p), np.sin(p)])  # the road's normal, camera frame
        self._ground = self._new_ground()

    # ------------------------------------------------------------------ API
    def reset(self) -> None:
        """Drop the map; initialisation starts again with the next frame (new map id)."""
        self._deferred = None
        self._found_keyframe = False
        self._tracks = Tracks.empty()
        self._map.clear()
        self._kf_ids, self._kf_uvs = np.zeros(0, np.int64), np.zeros((0, 2))
        self._ref = None
        self._vel = None
        self._ground = self._new_ground()  # a new map has a new unit
        self._lost = None
        self._last_good = None
        self._gyro_kf = None
        self.state = VoState.INITIALIZING

    def _new_ground(self) -> ground.GroundScale | None:
        o = self.options
        if not o.ground_scale:
            return None
        return ground.GroundScale(o.ground_reference_keyframes, o.ground_gain, o.ground_max_step,
                                  o.ground_max_deviation)

    def process(self, image: NDArray[np.uint8], t_ns: int, R_prev_cur: Array | None = None,
                defer_mapping: bool = False, gyro: GyroRotation | None = None) -> VoResult:
        """
        Process one grey frame (H, W) uint8 stamped ``t_ns`` [ns].

        ``R_prev_cur`` (3x3): optional rotation of this camera frame in the previous one
        (``R_{C_prev C_cur}``, e.g. integrated gyro) used as a prior. ``defer_mapping``: return
        the tracked pose before a keyframe's mapping work (descriptor check, triangulation,
        feature detection, local BA); that work then runs in :meth:`flush`, or at the latest
        before the next frame. The pose then comes out without waiting for the BA.
        ``gyro``: this frame's gyro rotation with its bias removed and its error, for the local
        BA's rotation priors (``ba_gyro_prior``; ignored without it).
        """
        self._check_image(image, t_ns)
        self.flush()
        if self._gyro_kf is not None:  # chained until the next keyframe
            self._gyro_kf = None if gyro is None else self._gyro_kf.then(gyro)
        self._defer = defer_mapping
        self.stats.frames += 1
        R_cur_prev = None if R_prev_cur is None else np.asarray(R_prev_cur, dtype=np.float64).T
        if self.state is VoState.TRACKING and self._prev_img is not None:
            tr, m = self._tracks, self._tracks.mp >= 0  # kept, should this frame lose the map
            self._last_good = (self._prev_img, tr.raw[m], tr.mp[m])  # (a mask's rows: copies)
        if self._prev_img is not None and len(self._tracks):
            self._track_klt(image, R_cur_prev)
        self._prev_img = image
        self._prev_t_ns = t_ns
        if self.state is VoState.TRACKING:
            result = self._track_frame(image, t_ns, R_cur_prev)
        else:
            found = self._relocalize(image, t_ns, R_cur_prev) if self._lost is not None else None
            result = found or self._initialize(image, t_ns, R_cur_prev)
        if result.state is VoState.TRACKING:
            self.stats.tracked_frames += 1
            self.stats.inliers_sum += result.inliers
        return result

    @property
    def init_attempt(self) -> InitAttempt:
        """Return what the last initialisation attempt saw (tracks, flow, inliers, why)."""
        return self._init.last

    def flush(self) -> None:
        """Run the keyframe work a deferred frame left (no-op if none)."""
        if self._deferred is not None:
            image, self._deferred = self._deferred, None
            self._make_keyframe(image)

    # ------------------------------------------------------------------ checks
    def _check_image(self, image: NDArray[np.uint8], t_ns: int) -> None:
        cam = self.camera
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
            raise DataError("image", "expected a grey (H, W) uint8 array")
        if image.shape != (cam.height, cam.width):
            raise DataError("image", f"size {image.shape[1]}x{image.shape[0]} differs from the "
                                     f"camera's {cam.width}x{cam.height}")
        if self._prev_t_ns is not None and t_ns <= self._prev_t_ns:
            raise DataError("image stamp", f"{t_ns} ns does not increase (last {self._prev_t_ns})")

    # ------------------------------------------------------------------ tracking
    def _predict(self, R_cur_prev: Array | None) -> tuple[Array, Array]:
        """Predicted T_CV of the new frame: gyro rotation and/or constant velocity."""
        return predict_pose(self._R_CV, self._t_CV, self._vel, R_cur_prev)

    def _track_klt(self, image: NDArray[np.uint8], R_cur_prev: Array | None) -> None:
        """Move the tracks into the new frame (drop failures and out-of-image points)."""
        tr = self._tracks
        cam = self.camera
        guess = tr.raw.copy()
        R_rel = R_cur_prev
        if R_rel is None and self._vel is not None and self.state is VoState.TRACKING:
            R_rel = self._vel[0]
        if R_rel is not None:  # infinite homography K R K^-1 (rotation-only prediction)
            Hm = cam.K @ R_rel @ np.linalg.inv(cam.K)
            g = cv2.perspectiveTransform(tr.raw.reshape(-1, 1, 2).astype(np.float64), Hm)
            guess = g.reshape(-1, 2).astype(np.float32)
        if self.state is VoState.TRACKING and self._vel is not None:
            mapped = tr.mp >= 0
            if np.any(mapped):
                R_p, t_p = self._predict(R_cur_prev)
                X = self._map.positions(tr.mp[mapped])
                p_C = X @ R_p.T + t_p
                ok = p_C[:, 2] > 0.05
                idx = np.nonzero(mapped)[0][ok]
                guess[idx] = cam.project_raw(p_C[ok]).astype(np.float32)
        assert self._prev_img is not None
        nxt, ok = self._klt.track(self._prev_img, image, tr.raw, guess)
        tr.raw = nxt
        self._tracks = tr.select(ok)
        self._tracks.uv = cam.undistort(self._tracks.raw)

    def _track_frame(self, image: NDArray[np.uint8], t_ns: int,
                     R_cur_prev: Array | None) -> VoResult:
        o = self.options
        cam = self.camera
        tr = self._tracks
        mapped = np.nonzero(tr.mp >= 0)[0]
        if len(mapped) < o.min_tracked_points:
            return self._lose(image, t_ns, len(tr), R_cur_prev)
        X = self._map.positions(tr.mp[mapped])
        uv = tr.uv[mapped]
        R_p, t_p = self._predict(R_cur_prev)
        pose = solve_pnp(X, uv, cam.K, R_p, t_p, o.ransac_threshold_px * 2,
                         o.min_tracked_points, 100)
        if pose is None:
            return self._lose(image, t_ns, len(tr), R_cur_prev)
        R, t, good = pose
        keep = np.ones(len(tr), dtype=bool)
        keep[mapped[~good]] = False
        self._tracks = tr.select(keep)
        self._vel = (R @ self._R_CV.T, t - R @ self._R_CV.T @ self._t_CV)
        self._R_CV, self._t_CV = R, t
        self._frames_since_kf += 1
        n_mapped = int(np.count_nonzero(self._tracks.mp >= 0))
        is_kf = self._need_keyframe(n_mapped)
        cov = self._pose_covariance(X[good], uv[good])
        if is_kf:
            if self._defer:
                self._deferred = image  # mapping after the pose is out (see flush)
            else:
                self._make_keyframe(image)
        R_VC, p_VC = invert(self._R_CV, self._t_CV)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_VC, p_VC
        return VoResult(t_ns, VoState.TRACKING, self.map_id, T, cov, int(good.sum()),
                        len(self._tracks), len(self._map.points), is_kf, self._unit_ns)

    def _need_keyframe(self, n_mapped: int) -> bool:
        o = self.options
        if self._frames_since_kf >= o.keyframe_max_frames:
            return True
        if n_mapped < o.keyframe_min_tracked_ratio * self._kf_mapped:
            return True
        if n_mapped < o.keyframe_min_mapped:
            return True
        tr = self._tracks
        mapped = tr.mp >= 0
        ids = tr.mp[mapped]
        if len(ids) and len(self._kf_ids):
            # the flow since the last keyframe of the tracks it already had
            at = np.minimum(np.searchsorted(self._kf_ids, ids), len(self._kf_ids) - 1)
            seen = self._kf_ids[at] == ids
            if np.any(seen):
                flow = np.linalg.norm(tr.uv[mapped][seen] - self._kf_uvs[at[seen]], axis=1)
                if float(np.median(flow)) > o.keyframe_parallax_px:
                    return True
        return False

    def _lose(self, image: NDArray[np.uint8], t_ns: int, tracked: int,
              R_cur_prev: Array | None) -> VoResult:
        self.stats.lost += 1
        lost = None
        if self.options.relocalize_max_s > 0 and self._map.kfs and self._last_good is not None:
            lost = LostMap(self._map, self.map_id, self._R_CV.copy(), self._t_CV.copy(),
                           self._vel, t_ns, self._ground, self._unit_ns, *self._last_good)
            self._map = self._map.successor()  # the new map's ids go on from the lost one's
        self.reset()
        self._start_reference(image, t_ns)
        self._lost = lost
        if lost is not None:  # this very frame may show it again (its tracks were what failed)
            found = self._relocalize(image, t_ns, R_cur_prev)
            if found is not None:
                return found
        return VoResult(t_ns, VoState.LOST, self.map_id, tracked=tracked)

    def _relocalize(self, image: NDArray[np.uint8], t_ns: int,
                    R_cur_prev: Array | None) -> VoResult | None:
        """Look for the lost map in this frame; found, go on in it (see :mod:`.relocalizer`)."""
        lost = self._lost
        assert lost is not None
        o = self.options
        if (t_ns - lost.t_ns) * 1e-9 > o.relocalize_max_s:
            self._lost = None  # too long: only the new map's initialisation goes on
            return None
        lost.advance(R_cur_prev)
        found = relocalize(lost, image, self.camera, self._klt, o)
        if found is None:
            return None
        # the lost map is the map again; the new one's reference frame is dropped
        lost.map.continue_ids(self._map)
        self._map = lost.map
        self.map_id, self._ground, self._unit_ns = lost.map_id, lost.ground, lost.unit_ns
        self._lost, self._ref = None, None
        n = len(found.pids)
        tid = np.arange(self._next_track, self._next_track + n, dtype=np.int64)
        self._next_track += n
        desc = np.array([self._map.desc[int(i)] for i in found.pids], dtype=np.uint8)
        self._tracks = Tracks(found.raw, found.uv, found.pids.copy(),
                              np.full(n, self._map.kfs[-1].id, np.int64), found.uv.copy(),
                              desc, tid)
        self._R_CV, self._t_CV, self._vel = found.R_CV, found.t_CV, lost.vel
        self.state = VoState.TRACKING
        self.stats.relocalizations += 1
        self._found_keyframe = True
        cov = self._pose_covariance(found.X, found.uv)
        if self._defer:  # a keyframe here: new features, the BA with the pose found
            self._deferred = image
        else:
            self._make_keyframe(image)
        R_VC, p_VC = invert(self._R_CV, self._t_CV)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_VC, p_VC
        return VoResult(t_ns, VoState.TRACKING, self.map_id, T, cov, n, len(self._tracks),
                        len(self._map.points), True, self._unit_ns)

    def _pose_covariance(self, X: Array, uv: Array) -> Array:
        """6x6 covariance of (p_VC, theta in V) from the reprojection information."""
        o = self.options
        R, t = self._R_CV, self._t_CV
        RX = X @ R.T
        J = ba.pose_jacobian(self.camera.K, RX, RX + t)[0].reshape(-1, 6)
        info = J.T @ J / o.pixel_sigma**2
        try:
            cov_CV = np.linalg.inv(info + 1e-9 * np.eye(6)) * o.covariance_inflation
        except np.linalg.LinAlgError:
            cov_CV = np.eye(6)
        R_VC = R.T
        M = np.zeros((6, 6))  # d(p_VC, theta_V) / d(dtheta, dt) of T_CV
        M[:3, :3] = -R_VC @ skew(t)
        M[:3, 3:] = -R_VC
        M[3:, :3] = -R_VC
        cov = M @ cov_CV @ M.T
        return np.asarray(0.5 * (cov + cov.T), dtype=np.float64)

    # ------------------------------------------------------------------ features
    def _detect(self, image: NDArray[np.uint8], existing: Array, limit: int,
                corners: tuple[NDArray[np.float32], Array] | None = None) -> Tracks:
        """
        Detect new corners away from ``existing`` raw pixels, spread over the image.

        ``corners``: the image's FAST corners (pixels, responses) in the valid region, when a
        caller already has them (one FAST run per keyframe).
        """
        if limit <= 0:
            return Tracks.empty()
        pts, _ = self._corners.select(*self._free_corners(image, existing, corners), limit)
        if not len(pts):
            return Tracks.empty()
        got, desc0 = self._descriptors_at(image, pts)
        raw = pts[got]
        n = len(raw)
        tid = np.arange(self._next_track, self._next_track + n, dtype=np.int64)
        self._next_track += n
        return Tracks(raw, self.camera.undistort(raw), -np.ones(n, np.int64),
                      -np.ones(n, np.int64), np.zeros((n, 2)), desc0, tid)

    def _valid_region(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """
        Return the mask of the image's valid region (no rectification border).

        A rectification border does not move: the valid region is found at each new reference
        frame (a new map) and kept for the map's keyframes.
        """
        if self._valid is None or self.state is not VoState.TRACKING:
            self._valid = features.valid_region_mask(image)
        return self._valid

    def _free_corners(self, image: NDArray[np.uint8], existing: Array,
                      corners: tuple[NDArray[np.float32], Array] | None,
                      ) -> tuple[NDArray[np.float32], Array]:
        """FAST corners of the valid region away from ``existing`` pixels: (pixels, responses)."""
        free = features.free_mask(self._valid_region(image), existing,
                                  self.options.min_feature_distance_px)
        if corners is None:
            return self._corners.corners(image, free)
        keep = features.inside(corners[0], free)
        return corners[0][keep], corners[1][keep]

    def _descriptors_at(self, image: NDArray[np.uint8], raw: Array) -> tuple[Array, Array]:
        """ORB descriptors at raw pixels: (indices that got one, (n, 32) descriptors)."""
        return features.descriptors_at(self._orb, image, raw)

    # ------------------------------------------------------------------ initialisation
    def _start_reference(self, image: NDArray[np.uint8], t_ns: int) -> None:
        self._tracks = self._detect(image, np.zeros((0, 2)), self.options.max_features)
        self._ref = self._tracks.select(np.arange(len(self._tracks)))
        self._tracks.anchor_uv = self._tracks.uv.copy()  # reference pixels ride along
        self._init.restart(t_ns)

    def _initialize(self, image: NDArray[np.uint8], t_ns: int,
                    R_cur_prev: Array | None) -> VoResult:
        o = self.options
        self.state = VoState.INITIALIZING
        if self._ref is None or len(self._tracks) < o.init_min_points:
            self._start_reference(image, t_ns)
            return VoResult(t_ns, VoState.INITIALIZING, self.map_id, tracked=len(self._tracks))
        tr = self._tracks
        uv0, uv1 = tr.anchor_uv, tr.uv
        found = self._init.step(uv0, uv1, R_cur_prev)
        if found is None:
            if self._init.expired:
                self._start_reference(image, t_ns)
            return VoResult(t_ns, VoState.INITIALIZING, self.map_id, tracked=len(tr))
        R, t = found.R, found.t
        # the new map
        self.map_id += 1
        self._lost = None  # a new map: the lost one is not looked for any more
        if self.map_id > 0:
            self.stats.reinitializations += 1
        kf0 = Keyframe(self._new_kf_id(), np.eye(3), np.zeros(3), t_ns=self._init.ref_t_ns)
        kf1 = Keyframe(self._new_kf_id(), R, t, t_ns=t_ns)
        self._map.kfs = [kf0, kf1]
        mp = -np.ones(len(tr), np.int64)
        for X, j in zip(found.X, found.rows):
            pid = self._map.add_point(X, tr.desc[j])
            kf0.obs[pid] = uv0[j]
            kf1.obs[pid] = uv1[j]
            mp[j] = pid
        tr.mp = mp
        tr.anchor_kf = np.where(mp >= 0, kf1.id, kf0.id)
        tr.anchor_uv = np.where((mp >= 0)[:, None], uv1, uv0)
        self._R_CV, self._t_CV = R, t
        self._vel = None
        self.state = VoState.TRACKING
        self._ref = None
        self._after_keyframe(image)
        R_VC, p_VC = invert(R, t)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_VC, p_VC
        cov = self._pose_covariance(found.X, uv1[found.rows])
        self._unit_ns = (self._init.ref_t_ns, t_ns)
        return VoResult(t_ns, VoState.TRACKING, self.map_id, T, cov, len(found.rows),
                        len(self._tracks), len(self._map.points), True, self._unit_ns)

    def _new_kf_id(self) -> int:
        self.stats.keyframes += 1
        return self._map.new_keyframe_id()

    def _triangulate(self, R0: Array, t0: Array, uv0: Array, R1: Array, t1: Array,
                     uv1: Array) -> tuple[Array, NDArray[np.bool_], Array]:
        """Points in V (N, 3), the checks passed (N,), parallax angle [deg] (N,)."""
        o = self.options
        return two_view.triangulate(self.camera.K, R0, t0, uv0, R1, t1, uv1,
                                    o.max_reprojection_px, o.triangulation_min_angle_deg)

    # ------------------------------------------------------------------ keyframes
    def _make_keyframe(self, image: NDArray[np.uint8]) -> None:
        o = self.options
        # the new features' FAST corners do not depend on this mapping work: found meanwhile
        corners = self._helpers.submit(self._corners.corners, image, self._valid_region(image))
        tr = self._tracks
        # the descriptor check of the KLT tracks that carry a map point (the triangulation below
        # concerns only the tracks without one, which the check leaves alone). Computed here,
        # beside the FAST run, not on a helper: a helper's call would then wait for the GIL
        # behind the triangulation's Python work (1.25 ms a keyframe on KITTI 06)
        mapped = np.nonzero(tr.mp >= 0)[0]
        check = None
        # a found map's keyframe skips the check: its tracks are the found map's PnP inliers,
        # their pixels carried by KLT across the gap from the last good frame, and compared
        # with descriptors made frames before they drop good matches (EISATS after 3 black
        # frames: 57 found, 24 left, fewer than min_tracked_points: lost on the next frame)
        found_map, self._found_keyframe = self._found_keyframe, False
        if len(mapped) and not found_map:
            check = self._descriptors_at(image, tr.raw[mapped])
        assert self._prev_t_ns is not None  # this frame's (a deferred one's until the next frame)
        kf = Keyframe(self._new_kf_id(), self._R_CV.copy(), self._t_CV.copy(),
                      t_ns=self._prev_t_ns)
        lm = self._map
        if self._gyro_kf is not None and lm.kfs:
            kf.R_gyro, kf.gyro_sigma_rad = self._gyro_kf.R_prev_cur, self._gyro_kf.sigma_rad
            kf.gyro_ref = lm.kfs[-1].id
        kfs = {k.id: k for k in lm.kfs}
        # triangulate unmapped tracks against their first keyframe
        new_obs: list[tuple[int, Array]] = []  # this keyframe's views of the new points
        cand = np.nonzero((tr.mp < 0) & (tr.anchor_kf >= 0))[0]
        for a in unique_ints(tr.anchor_kf[cand]):
            anchor = kfs.get(int(a))
            sel = cand[tr.anchor_kf[cand] == a]
            if anchor is None:
                tr.anchor_kf[sel] = kf.id
                tr.anchor_uv[sel] = tr.uv[sel]
                continue
            X, good, _ = self._triangulate(anchor.R_CV, anchor.t_CV, tr.anchor_uv[sel],
                                           kf.R_CV, kf.t_CV, tr.uv[sel])
            for k in np.nonzero(good)[0]:
                j = sel[k]
                pid = lm.add_point(X[k], tr.desc[j])
                anchor.obs[pid] = tr.anchor_uv[j]
                new_obs.append((pid, tr.uv[j]))
                tr.mp[j] = pid
                for kid, uv in lm.pending_obs.pop(int(tr.tid[j]), []):
                    if kid in kfs:
                        kfs[kid].obs[pid] = uv
        keep = np.ones(len(tr), dtype=bool)
        if check is not None:  # drop the tracks whose descriptor moved too far from the point's
            got, desc = check
            ref = np.array([self._map.desc[int(i)] for i in tr.mp[mapped[got]]])
            dist = np.unpackbits(np.bitwise_xor(desc, ref), axis=1).sum(axis=1)
            keep[mapped[got[dist > o.descriptor_max_distance]]] = False
        # the keyframe's views: the mapped tracks kept, then the new points
        for j in mapped[keep[mapped]]:
            kf.obs[int(tr.mp[j])] = tr.uv[j]
        for pid, uv in new_obs:
            kf.obs[pid] = uv
        tr = tr.select(keep)
        if o.multi_view_points:  # this keyframe's view of the tracks still waiting for parallax
            alive = {int(i) for i in tr.tid}
            lm.pending_obs = {i: v for i, v in lm.pending_obs.items() if i in alive}
            waiting = (tr.mp < 0) & (tr.anchor_kf >= 0) & (tr.anchor_kf != kf.id)
            for j in np.nonzero(waiting)[0]:
                lm.pending_obs.setdefault(int(tr.tid[j]), []).append(
                    (kf.id, tr.uv[j].copy()))
        new_anchor = (tr.mp < 0) & (tr.anchor_kf < 0)
        tr.anchor_kf[new_anchor] = kf.id
        tr.anchor_uv[new_anchor] = tr.uv[new_anchor]
        self._tracks = tr
        lm.push_keyframe(kf)
        try:
            self._local_ba()
            self._hold_unit_with_ground()
        finally:
            found = corners.result()  # taken even when the mapping fails (one FAST at a time)
        self._after_keyframe(image, found)

    def _after_keyframe(self, image: NDArray[np.uint8],
                        corners: tuple[NDArray[np.float32], Array] | None = None) -> None:
        """
        Cull, detect new features, remember the keyframe's pixels.

        ``corners``: the image's FAST corners in the valid region (pixels, responses), when the
        caller found them already; else found here.
        """
        o = self.options
        tr = self._tracks
        self._map.cull({int(i) for i in tr.mp[tr.mp >= 0]})
        if self._map.retired:  # the search and the new features share one FAST run
            if corners is None:
                corners = self._corners.corners(image, self._valid_region(image))
            tr = self._tracks = tr.extend(self._revive(image, tr.raw, corners))
        new = self._detect(image, tr.raw, o.max_features - len(tr), corners)
        if len(new):
            kf = self._map.kfs[-1]
            new.anchor_kf[:] = kf.id
            new.anchor_uv = new.uv.copy()
            tr = tr.extend(new)
        self._tracks = tr
        self._frames_since_kf = 0
        if o.ba_gyro_prior:
            self._gyro_kf = GyroRotation(np.eye(3), 0.0)
        self._kf_mapped = int(np.count_nonzero(tr.mp >= 0))
        mapped = tr.mp >= 0
        order = np.argsort(tr.mp[mapped], kind="stable")
        self._kf_ids, self._kf_uvs = tr.mp[mapped][order], tr.uv[mapped][order]

    def _revive(self, image: NDArray[np.uint8], existing: Array,
                corners: tuple[NDArray[np.float32], Array]) -> Tracks:
        """
        Find retired map points again in the new keyframe: new tracks on them (maybe empty).

        ORB features detected away from the ``existing`` tracks (raw pixels) are matched to the
        retired points in view (:meth:`LocalMap.match_retired`). ``corners``: the keyframe's
        FAST corners in the valid region (pixels, responses).
        """
        lm, cam = self._map, self.camera
        pids, uv = lm.retired_in_view(cam)
        if len(pids) == 0:
            return Tracks.empty()
        pts, _ = self._corners.select(*self._free_corners(image, existing, corners),
                                      self.options.max_features)
        if not len(pts):
            return Tracks.empty()
        got, desc = self._descriptors_at(image, pts)
        if len(got) == 0:
            return Tracks.empty()
        raw = pts[got]
        kp_uv = cam.undistort(raw)
        pairs = lm.match_retired(pids, uv, kp_uv, desc)
        n = len(pairs)
        if n == 0:
            return Tracks.empty()
        self.stats.revived_points += n
        sel = np.array([j for j, _ in pairs], dtype=np.int64)
        tid = np.arange(self._next_track, self._next_track + n, dtype=np.int64)
        self._next_track += n
        return Tracks(raw[sel], kp_uv[sel], np.array([p for _, p in pairs], dtype=np.int64),
                      np.full(n, lm.kfs[-1].id, np.int64), kp_uv[sel].copy(), desc[sel], tid)

    def _local_ba(self) -> None:
        """Run the window's BA (every ``ba_every_keyframes``); drop its rejected points' tracks."""
        if self._map.kfs[-1].id % self.options.ba_every_keyframes:
            return
        start = time.perf_counter()
        bad_pts = self._map.bundle_adjust(self.camera.K)
        self.stats.ba_seconds += time.perf_counter() - start
        if bad_pts is None:
            return
        self.stats.ba_runs += 1
        tr = self._tracks
        drop = np.isin(tr.mp, np.array(sorted(bad_pts), dtype=np.int64))
        self._tracks = tr.select(~drop)
        kf = self._map.kfs[-1]
        self._R_CV, self._t_CV = kf.R_CV.copy(), kf.t_CV.copy()

    def _hold_unit_with_ground(self) -> None:
        """
        Rescale the local map towards the unit the road's height gave it (``ground_scale``).

        The road plane is fit to the live map points in front of the new keyframe (its camera
        frame: the window's road, not only what this keyframe sees); the factor
        from :class:`ground.GroundScale` scales every live point and keyframe centre about this
        keyframe's centre. A similarity leaves every reprojection unchanged, the current pose
        stays where it is, and the motion from here on comes out in the held unit. Retired points
        (``reuse_map_points``) keep their positions: the unit they were made in is the held one.
        """
        g = self._ground
        lm = self._map
        if g is None or len(lm.kfs) < 3:
            return
        o = self.options
        kf = lm.kfs[-1]
        if len(lm.points) < o.ground_min_points:
            return
        p_C = np.array(list(lm.points.values())) @ kf.R_CV.T + kf.t_CV
        plane = ground.fit_ground_plane(p_C[p_C[:, 2] > 0], self._down_C, o.ground_max_tilt_deg,
                                        o.ground_inlier_ratio, o.ground_min_points,
                                        o.ground_max_depth_ratio, seed=kf.id)
        if plane is not None:
            self.stats.ground_fits += 1
        f = g.factor(plane)
        if f == 1.0:
            return
        self.stats.ground_log_correction += float(np.log(f))
        lm.rescale(f, -kf.R_CV.T @ kf.t_CV)  # the pivot: this keyframe's centre in V [VO units]
        self._R_CV, self._t_CV = kf.R_CV.copy(), kf.t_CV.copy()
        if self._vel is not None:
            self._vel = (self._vel[0], f * self._vel[1])
