"""
Camera–IMU calibration from the data: time offset, camera-to-IMU rotation and focal length.

The gyro measures rotation in metric units and on its own clock; the images show the same
rotation, through the lens and on the camera's clock. Per pair of consecutive frames:

- the camera rotation ``R_{C0 C1}`` from KLT tracks: a pure-rotation fit of the undistorted rays
  (Kabsch, outliers removed) where it explains the tracks within ``rotation_only_max_px``, else
  the rotation of the essential matrix (several estimators, :mod:`vio_ros.core.vo.two_view`);
- the gyro rotation vector over the same interval shifted by the offset ``delta``:
  ``theta_I = F(t1 + delta) - F(t0 + delta)`` with ``F`` the running integral of the gyro.

Then, in turns (``iterations``):

1. the time offset: the ``delta`` (grid of ``offset_step_s``, then a parabola) at which one
   rotation ``R_CI`` best maps the gyro rotation vectors onto the camera's (Kabsch residual);
2. the rotation: ``theta_C = R_CI theta_I`` (hand-eye on rotation increments);
3. the focal length: on the pairs the pure rotation explains, the fx = fy (times the configured
   aspect) that makes the gyro's rotation predict the second frame's undistorted tracks best (the
   principle of gyro-based video stabilisers), by golden-section search.

Conventions: ``t_imu = t_cam + time_offset`` (Kalibr's timeshift_cam_imu); ``T_BS`` is the camera in
the IMU (body) frame, so its rotation is ``R_IC = R_CI^T``. Stamps are integer nanoseconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import quats_to_rots, so3_log
from vio_ros.core.io.formats import CameraConfig, ImuData
from vio_ros.core.vo import features, two_view
from vio_ros.core.vo.camera import CameraModel

Array = NDArray[Any]


@dataclass
class CalibrationOptions:
    """Options of :func:`calibrate` (units in brackets)."""

    max_offset_s: float = 0.2  # the time offset is searched within +- this [s]
    offset_step_s: float = 0.002  # grid step of that search, refined by a parabola [s]
    min_rotation_deg: float = 0.2  # frame pairs rotating less leave the rotation fits out [deg]
    rotation_only_max_px: float = 2.0  # a pure rotation explaining the tracks this well (median)
    # marks a rotation-dominant pair, used for the focal length [px]
    max_tracks: int = 300  # corners tracked per frame pair [-]
    min_axis_ratio: float = 0.2  # the rotation is estimated in full only when the gyro's
    # rotations span two axes: the second singular value of the rotation vectors at least this
    # fraction of the first; else only the dominant axis is aligned (a gimbal, a car) [-]
    focal_range: float = 0.5  # the focal length is searched within (1 +- this) x the given [-]
    iterations: int = 3  # offset -> rotation -> focal rounds [-]
    estimate_focal: bool = True
    max_relative_residual: float = 0.3  # a fit whose residual exceeds this fraction of the
    # camera's rotation per pair does not describe the images (a stabilised video, a rolling
    # shutter smear): the result is then marked unreliable [-]


@dataclass
class PairTracks:
    """KLT tracks of one frame pair: raw pixels in both frames (N, 2), stamps [ns]."""

    t0_ns: int
    t1_ns: int
    raw0: Array
    raw1: Array
    # a stabilised video: the rotation (3x3) from camera body into image coordinates at each
    # frame (GoPro IORI), None for a plain camera
    A0: Array | None = None
    A1: Array | None = None

    def body_rotation(self, R_img: Array) -> Array:
        """Return the camera body's ``R_{C1 C0}`` from the images' (rays: r1 = R r0)."""
        if self.A0 is None or self.A1 is None:
            return R_img
        return np.asarray(self.A1.T @ R_img @ self.A0, dtype=np.float64)

    def image_rotation(self, R_body: Array) -> Array:
        """Return the images' ``R_{C1 C0}`` from the camera body's (inverse of body_rotation)."""
        if self.A0 is None or self.A1 is None:
            return R_body
        return np.asarray(self.A1 @ R_body @ self.A0.T, dtype=np.float64)


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found, and how well it fits."""

    time_offset_s: float  # t_imu = t_cam + time_offset
    R_IC: Array  # (3, 3) camera rotation in the IMU frame
    fx: float  # [px]
    fy: float  # [px]
    pairs: int  # frame pairs used for the offset and rotation
    rotation_pairs: int  # rotation-dominant pairs used for the focal length
    residual_deg: float  # RMS of |theta_C - R_CI theta_I| per pair [deg]
    relative_residual: float = math.inf  # residual / RMS camera rotation per pair [-]
    reliable: bool = False  # enough pairs and relative_residual <= max_relative_residual
    rotation_observable: bool = True  # False: one rotation axis only, the prior kept about it
    axis_ratio: float = 0.0  # second / first singular value of the gyro rotation vectors [-]
    history: list[dict[str, float]] = field(default_factory=list)

    def camera(self, base: CameraConfig) -> CameraConfig:
        """Return ``base`` with this rotation (translation kept), focal length and offset."""
        T = base.T_BS.copy()
        T[:3, :3] = self.R_IC
        intr = base.intrinsics.copy()
        intr[0], intr[1] = self.fx, self.fy
        return CameraConfig(T_BS=T, intrinsics=intr, distortion=base.distortion.copy(),
                            resolution=base.resolution, rate_hz=base.rate_hz,
                            distortion_model=base.distortion_model,
                            time_offset_s=self.time_offset_s)


def track_pairs(images: Iterable[NDArray[np.uint8]], stamps: list[int],
                max_tracks: int = 300,
                image_rotation: Callable[[int], Array | None] | None = None,
                ) -> list[PairTracks]:
    """
    KLT tracks (forward-backward checked) between every two consecutive frames.

    ``image_rotation(t_ns)``: a stabilised video's rotation A (3x3) from camera body into image
    coordinates at frame ``t_ns`` (pairs without one on both frames are left out).
    """
    detector = features.CornerDetector(10, 10.0, 48.0)
    out: list[PairTracks] = []
    prev: NDArray[np.uint8] | None = None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)
    for k, img in enumerate(images):
        if prev is not None:
            p0, _ = detector.detect(prev, features.valid_region_mask(prev), max_tracks)
            if len(p0) >= 8:
                p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, p0.reshape(-1, 1, 2), None,
                                                     winSize=(21, 21), maxLevel=3,
                                                     criteria=crit)
                back, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, None, winSize=(21, 21),
                                                        maxLevel=3, criteria=crit)
                p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
                ok = (st.ravel() > 0) & (st2.ravel() > 0) \
                    & (np.linalg.norm(back - p0, axis=1) < 1.0)
                A0 = A1 = None
                if image_rotation is not None:
                    A0, A1 = image_rotation(stamps[k - 1]), image_rotation(stamps[k])
                usable = image_rotation is None or (A0 is not None and A1 is not None)
                if ok.sum() >= 8 and usable:
                    out.append(PairTracks(stamps[k - 1], stamps[k], p0[ok].astype(np.float64),
                                          p1[ok].astype(np.float64), A0, A1))
        prev = img
    return out


def _rays(uv: Array, K: Array) -> Array:
    n = two_view.normalize(uv, K)
    r = np.hstack([n, np.ones((len(n), 1))])
    return np.asarray(r / np.linalg.norm(r, axis=1, keepdims=True), dtype=np.float64)


def kabsch(a: Array, b: Array, w: Array | None = None) -> Array:
    """Return the rotation R (3x3) minimising sum w |b - R a|^2 over (N, 3) vector sets."""
    w = np.ones(len(a)) if w is None else w
    H = (a * w[:, None]).T @ b
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return np.asarray(Vt.T @ D @ U.T, dtype=np.float64)


def pair_rotation(pair: PairTracks, cam: CameraModel,
                  rotation_only_max_px: float) -> tuple[Array, bool, float] | None:
    """
    Estimate the camera rotation of one frame pair.

    Returns ``R_{C1 C0}`` (rays: r1 = R r0), whether a pure rotation explains the tracks
    (median residual under ``rotation_only_max_px``) and that residual [px]; None if neither
    model fits.
    """
    uv0, uv1 = cam.undistort(pair.raw0), cam.undistort(pair.raw1)
    r0, r1 = _rays(uv0, cam.K), _rays(uv1, cam.K)
    f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    keep = np.ones(len(r0), dtype=bool)
    R = np.eye(3)
    err = np.zeros(len(r0))
    for _ in range(3):  # refit without the outliers of the previous fit
        R = kabsch(r0[keep], r1[keep])
        err = f * np.linalg.norm(np.cross(r0 @ R.T, r1), axis=1)  # ~ the pixel error
        keep = err < max(3.0 * float(np.median(err[keep])), 0.5)
        if keep.sum() < 8:
            return None
    med = float(np.median(err[keep]))
    if med <= rotation_only_max_px:
        return R, True, med
    ess = two_view.find_essential(uv0, uv1, cam.K, 1.0)
    if ess is None or ess.count < 15:
        return None
    R_e, _, front = two_view.recover_pose(ess.M, uv0, uv1, cam.K, ess.inliers)
    if front.sum() < 15:
        return None
    return R_e, False, med


class _GyroIntegral:
    """Running integral F(t) of the gyro (3,) [rad]: theta over [a, b] = F(b) - F(a)."""

    def __init__(self, imu: ImuData) -> None:
        t = imu.t_ns.astype(np.float64) * 1e-9
        self.t0 = t[0]
        self.t = t - self.t0
        dt = np.diff(self.t)
        inc = 0.5 * (imu.w[1:] + imu.w[:-1]) * dt[:, None]
        self.F = np.vstack([np.zeros(3), np.cumsum(inc, axis=0)])

    def between(self, a_s: Array, b_s: Array) -> Array:
        """Rotation vectors (N, 3) [rad] over [a, b] (seconds on the IMU clock, absolute)."""
        a, b = a_s - self.t0, b_s - self.t0
        return np.column_stack([np.interp(b, self.t, self.F[:, i])
                                - np.interp(a, self.t, self.F[:, i]) for i in range(3)])


def axis_ratio(theta_I: Array) -> float:
    """Second over first singular value of rotation vectors (N, 3): 0 for one axis only."""
    s = np.linalg.svd(np.asarray(theta_I), compute_uv=False)
    return float(s[1] / s[0]) if len(s) > 1 and s[0] > 0 else 0.0


def align_axis(theta_C: Array, theta_I: Array, R_prior: Array) -> Array:
    """
    Turn ``R_prior`` (R_CI) by the least that maps the gyro's dominant axis onto the camera's.

    That is all rotations about one axis can tell.
    """
    _, _, Vt = np.linalg.svd(theta_I, full_matrices=False)
    a_I = Vt[0]
    a_C = theta_C.T @ (theta_I @ a_I)  # the camera's rotation along the same motion
    a_C /= max(float(np.linalg.norm(a_C)), 1e-12)
    b = R_prior @ a_I
    v = np.cross(b, a_C)
    c = float(np.clip(b @ a_C, -1.0, 1.0))
    angle = math.atan2(float(np.linalg.norm(v)), c)
    if angle < 1e-12:
        return R_prior
    R_align = cv2.Rodrigues(v / np.linalg.norm(v) * angle)[0]
    return np.asarray(R_align @ R_prior, dtype=np.float64)


def _fit(theta_C: Array, theta_I: Array,
         R_prior: Array | None = None) -> tuple[Array, float]:
    """
    Fit R_CI; return it and the RMS residual [rad] of theta_C - R_CI theta_I.

    Kabsch, or with ``R_prior`` the prior turned only to align the dominant axis.
    """
    R = kabsch(theta_I, theta_C) if R_prior is None else align_axis(theta_C, theta_I, R_prior)
    res = theta_C - theta_I @ R.T
    return R, float(np.sqrt(np.mean(np.sum(res * res, axis=1))))


def _offset_search(gyro: _GyroIntegral, t0: Array, t1: Array, theta_C: Array,
                   o: CalibrationOptions,
                   R_prior: Array | None) -> tuple[float, Array, float]:
    """Find the offset minimising the rotation fit's residual: a grid, then a parabola."""
    grid = np.arange(-o.max_offset_s, o.max_offset_s + 0.5 * o.offset_step_s, o.offset_step_s)
    cost = np.array([_fit(theta_C, gyro.between(t0 + d, t1 + d), R_prior)[1] for d in grid])
    k = int(np.argmin(cost))
    best = float(grid[k])
    if 0 < k < len(grid) - 1:
        c0, c1, c2 = cost[k - 1], cost[k], cost[k + 1]
        den = c0 - 2.0 * c1 + c2
        if den > 0:
            best += 0.5 * o.offset_step_s * (c0 - c2) / den
    R, rms = _fit(theta_C, gyro.between(t0 + best, t1 + best), R_prior)
    return best, R, rms


def _focal_cost(scale: float, pairs: list[PairTracks], base: CameraModel, R_CI: Array,
                theta_I: Array) -> float:
    """Return the truncated RMS pixel error of the gyro-predicted second views at a focal."""
    K = base.K.copy()
    K[0, 0] *= scale
    K[1, 1] *= scale
    cam = CameraModel(K, base.width, base.height, base.distortion, base.model)
    sq: list[Array] = []
    for pair, th in zip(pairs, theta_I):
        R_C1C0 = pair.image_rotation(cv2.Rodrigues(R_CI @ th)[0].T)  # rays: r1 = R r0
        uv0, uv1 = cam.undistort(pair.raw0), cam.undistort(pair.raw1)
        p = _rays(uv0, K) @ R_C1C0.T
        pred = cam.project(p[p[:, 2] > 1e-6])
        e = np.linalg.norm(pred - uv1[p[:, 2] > 1e-6], axis=1)
        sq.append(np.minimum(e, 5.0) ** 2)
    return float(np.sqrt(np.mean(np.concatenate(sq)))) if sq else math.inf


def _golden(fn: Any, lo: float, hi: float, tol: float = 1e-4) -> float:
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = fn(c), fn(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = fn(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = fn(d)
    return 0.5 * (a + b)


def calibrate(pairs: list[PairTracks], imu: ImuData, camera: CameraConfig,
              options: CalibrationOptions | None = None) -> CalibrationResult:
    """
    Estimate the time offset, ``R_IC`` and the focal length from tracked frame pairs and the IMU.

    ``camera``: the starting camera (intrinsics, distortion; its ``T_BS`` rotation is not used).
    """
    o = options or CalibrationOptions()
    gyro = _GyroIntegral(imu)
    base = CameraModel.from_config(camera)
    scale = 1.0
    history: list[dict[str, float]] = []
    offset, R_CI, rms = 0.0, camera.T_BS[:3, :3].T.copy(), math.inf
    used = rot_pairs = 0
    ratio, observable = 0.0, False
    rel = math.inf
    for _ in range(max(1, o.iterations)):
        K = base.K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        cam = CameraModel(K, base.width, base.height, base.distortion, base.model)
        rows = []
        for pair in pairs:
            got = pair_rotation(pair, cam, o.rotation_only_max_px)
            if got is None:
                continue
            R_C1C0, rot_only, _ = got
            R_C1C0 = pair.body_rotation(R_C1C0)
            th = so3_log(R_C1C0.T)  # theta_C: the rotation of frame 1 in frame 0 (C0 <- C1)
            if np.degrees(np.linalg.norm(th)) >= o.min_rotation_deg:
                rows.append((pair, th, rot_only))
        if len(rows) < 10:
            break
        t0 = np.array([p.t0_ns for p, _, _ in rows], dtype=np.float64) * 1e-9
        t1 = np.array([p.t1_ns for p, _, _ in rows], dtype=np.float64) * 1e-9
        theta_C = np.array([th for _, th, _ in rows])
        ratio = axis_ratio(gyro.between(t0 + offset, t1 + offset))
        observable = ratio >= o.min_axis_ratio
        R_prior = None if observable else camera.T_BS[:3, :3].T
        offset, R_CI, rms = _offset_search(gyro, t0, t1, theta_C, o, R_prior)
        rel = rms / max(float(np.sqrt(np.mean(np.sum(theta_C**2, axis=1)))), 1e-12)
        used = len(rows)
        rot = [k for k, (_, _, r) in enumerate(rows) if r]
        rot_pairs = len(rot)
        history.append({"time_offset_s": offset, "focal_scale": scale,
                        "residual_deg": math.degrees(rms), "pairs": float(used)})
        if not o.estimate_focal or rot_pairs < 5:
            break
        theta_I = gyro.between(t0 + offset, t1 + offset)[rot]
        sel = [rows[k][0] for k in rot]
        scale = _golden(partial(_focal_cost, pairs=sel, base=base, R_CI=R_CI, theta_I=theta_I),
                        1.0 - o.focal_range, 1.0 + o.focal_range)
    return CalibrationResult(offset, R_CI.T, float(base.K[0, 0] * scale),
                             float(base.K[1, 1] * scale), used, rot_pairs, math.degrees(rms),
                             rel, used >= 10 and rel <= o.max_relative_residual, observable,
                             ratio, history)


@dataclass
class VoClockOptions:
    """Options of :func:`vo_clock` (units in brackets)."""

    max_offset_s: float = 0.3  # the offset is searched within +- this [s]
    offset_step_s: float = 0.002  # grid step, refined by a parabola [s]
    min_rotation_deg: float = 0.05  # pose pairs rotating less are left out [deg]
    min_pairs: int = 20  # fewer pairs than this: no estimate [-]
    min_total_rotation_deg: float = 30.0  # the pairs must turn this much in all: a straight
    # drive carries no clock information [deg]
    max_relative_residual: float = 0.5  # as CalibrationOptions' (a VO's rotation increments
    # are noisier than KLT pure-rotation fits) [-]
    min_axis_ratio: float = 0.2  # as CalibrationOptions' [-]
    blocks: int = 5  # the std comes from the offsets of this many consecutive blocks [-]
    max_sigma_s: float = 0.005  # a larger std than this: not reliable [s]


@dataclass
class VoClockResult:
    """The VO's clock against the IMU's, from rotation: t_imu = t_vo + time_offset_s."""

    time_offset_s: float  # [s]
    sigma_s: float  # its std, from the spread of consecutive blocks' offsets [s]
    R_IC: Array  # (3, 3) the camera rotation in the IMU frame that fits best
    pairs: int  # consecutive pose pairs used
    rotation_deg: float  # their total rotation [deg]
    residual_deg: float  # RMS of |theta_C - R_CI theta_I| per pair [deg]
    relative_residual: float  # residual / RMS rotation per pair [-]
    reliable: bool  # enough pairs and rotation, a fit that describes them, a minimum inside
    # the searched range


def vo_clock(t_ns: NDArray[np.int64], q_VC: Array, imu: ImuData, camera: CameraConfig,
             options: VoClockOptions | None = None) -> VoClockResult | None:
    """
    Estimate a VO's time offset to the IMU from its rotation increments and the gyro's.

    The principle of :func:`calibrate` on poses instead of images: per pair of consecutive
    poses (stamps ``t_ns`` (N,) [ns], orientations ``q_VC`` (N, 4) [w, x, y, z]) the camera's
    rotation ``R_C0C1``; the offset is the shift of the gyro's intervals at which one rotation
    ``R_CI`` maps the gyro's rotation vectors onto them best. A VO whose poses are stamped
    with a frame's delay, or with its capture time on another clock, shows here; a loosely
    coupled filter takes such an offset for a wrong lambda whenever the vehicle accelerates.
    ``camera.T_BS``'s rotation is the prior about the axes one axis of rotation (a car) cannot
    tell. None with fewer than ``min_pairs`` pairs inside the IMU's span.
    """
    o = options or VoClockOptions()
    t = np.asarray(t_ns, dtype=np.float64) * 1e-9
    q = np.asarray(q_VC, dtype=np.float64)
    if len(t) < 2 or len(imu.t_ns) < 2:
        return None
    gyro = _GyroIntegral(imu)
    lo, hi = gyro.t0 + o.max_offset_s, gyro.t0 + gyro.t[-1] - o.max_offset_s
    R = quats_to_rots(q)
    rows = []
    for k in range(len(t) - 1):
        if t[k] < lo or t[k + 1] > hi or t[k + 1] <= t[k]:
            continue
        th = so3_log(R[k].T @ R[k + 1])  # theta_C: frame k+1 in frame k
        if np.degrees(np.linalg.norm(th)) >= o.min_rotation_deg:
            rows.append((t[k], t[k + 1], th))
    if len(rows) < o.min_pairs:
        return None
    t0 = np.array([r[0] for r in rows])
    t1 = np.array([r[1] for r in rows])
    theta_C = np.array([r[2] for r in rows])
    ratio = axis_ratio(gyro.between(t0, t1))
    R_prior = None if ratio >= o.min_axis_ratio else camera.T_BS[:3, :3].T
    search = CalibrationOptions(max_offset_s=o.max_offset_s, offset_step_s=o.offset_step_s)
    offset, R_CI, rms = _offset_search(gyro, t0, t1, theta_C, search, R_prior)
    # the std from the spread of the offsets of consecutive blocks of the pairs (the pose
    # pairs' errors are correlated: a residual-based std was 2-6 ms where repeats scatter by
    # 10 ms and more on a simulated drive)
    n = len(rows)
    blocks = [b for b in np.array_split(np.arange(n), o.blocks) if len(b) >= o.min_pairs // 2]
    d = np.array([_offset_search(gyro, t0[b], t1[b], theta_C[b], search, R_prior)[0]
                  for b in blocks])
    sigma = float(np.std(d, ddof=1) / math.sqrt(len(d))) if len(d) >= 3 else math.inf
    total = float(np.degrees(np.sum(np.linalg.norm(theta_C, axis=1))))
    rel = rms / max(float(np.sqrt(np.mean(np.sum(theta_C**2, axis=1)))), 1e-12)
    inside = abs(offset) < o.max_offset_s - 2.0 * o.offset_step_s
    reliable = (n >= o.min_pairs and total >= o.min_total_rotation_deg
                and rel <= o.max_relative_residual and inside and sigma <= o.max_sigma_s)
    return VoClockResult(offset, sigma, R_CI.T, n, total, math.degrees(rms), rel, reliable)
