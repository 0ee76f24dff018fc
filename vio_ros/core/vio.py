"""
Monocular VO + ESKF in one object, and the gyro rotation prior the VO uses.

:class:`VisualInertialOdometry` is the offline form (``vio_run``): one thread, IMU samples and
frames fed in stamp order. The node uses the same parts split over its threads: a
:class:`GyroIntegrator` in the IMU callback, a :class:`VisualOdometry` in the VO thread, and the
:class:`FusionPipeline` in the executor thread.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.eskf import ImuSample
from vio_ros.core.geometry import (
    Array,
    quat_multiply,
    quat_normalize,
    quat_to_rot,
    quats_to_rots,
    rot_to_quat,
    so3_exp,
)
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.options import ImuNoise, PipelineOptions
from vio_ros.core.pipeline import FusionPipeline
from vio_ros.core.trajectory import Trajectory
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.odometry import VisualOdometry, VoResult
from vio_ros.core.vo.tracks import GyroRotation


class GyroIntegrator:
    """
    Integrated gyro rotation over a sliding horizon.

    ``rotation(t0, t1)`` is ``R_{I(t0) I(t1)}``: the IMU orientation at t1 expressed in the IMU
    frame at t0 (gyro bias not removed; over one frame interval it is negligible).
    """

    def __init__(self, horizon_s: float = 3.0) -> None:
        self._horizon_ns = int(horizon_s * 1e9)
        self._hist: deque[tuple[int, Array]] = deque()  # (t_ns, R_{I0 I(t)})
        self._last: tuple[int, Array] | None = None

    def add(self, t_ns: int, w: Array) -> None:
        """Add one gyro sample (3,) [rad/s] of the IMU frame, stamps increasing."""
        if self._last is None:
            R = np.eye(3)
        else:
            t_prev, w_prev = self._last
            dt = (t_ns - t_prev) * 1e-9
            R = self._hist[-1][1] @ so3_exp(0.5 * (np.asarray(w) + w_prev) * dt)
        self._last = (t_ns, np.asarray(w, dtype=np.float64))
        self._hist.append((t_ns, R))
        while len(self._hist) > 2 and self._hist[1][0] < t_ns - self._horizon_ns:
            self._hist.popleft()

    def last_rate(self) -> Array | None:
        """Return the newest gyro sample (3,) [rad/s], or None before the first."""
        return None if self._last is None else self._last[1]

    def _at(self, t_ns: int) -> Array | None:
        h = self._hist
        if not h or t_ns < h[0][0] or t_ns > h[-1][0] + 20_000_000:
            return None
        # nearest sample at or before t (the buffer is short; scan from the end)
        for k in range(len(h) - 1, -1, -1):
            if h[k][0] <= t_ns:
                return h[k][1]
        return None

    def rotation(self, t0_ns: int, t1_ns: int) -> Array | None:
        """``R_{I(t0) I(t1)}`` (3x3), or None when the samples do not cover the interval."""
        a, b = self._at(t0_ns), self._at(t1_ns)
        if a is None or b is None:
            return None
        return np.asarray(a.T @ b, dtype=np.float64)


def camera_rotation_prior(R_II: Array, R_IC: Array) -> Array:
    """Camera rotation ``R_{C0 C1}`` from the IMU rotation ``R_{I0 I1}`` and ``R_IC``."""
    return np.asarray(R_IC.T @ R_II @ R_IC, dtype=np.float64)


def bias_free_rotation(R_II: Array, dt_s: float, bias: tuple[Array, float],
                       gyro_noise_density: float, R_IC: Array) -> GyroRotation:
    """
    Return the camera's gyro rotation ``R_{C0 C1}`` over ``dt_s`` [s], the filter's bias removed.

    ``R_II``: the raw integrated ``R_{I0 I1}``; ``bias``: (b_g (3,) [rad/s], its sigma
    [rad/s]). Its error: the bias' sigma over the interval plus the white noise's
    (``gyro_noise_density`` [rad/s/sqrt(Hz)]).
    """
    b, sigma_b = bias
    R = camera_rotation_prior(R_II @ so3_exp(-np.asarray(b) * dt_s), R_IC)
    return GyroRotation(R, sigma_b * dt_s + gyro_noise_density * float(np.sqrt(dt_s)))


def frame_rotations(gyro: GyroIntegrator, t0_ns: int, t1_ns: int, R_IC: Array,
                    bias: tuple[Array, float] | None, gyro_noise_density: float,
                    ) -> tuple[Array | None, GyroRotation | None]:
    """
    Return the VO's rotation inputs for a frame at ``t1_ns`` after one at ``t0_ns`` (camera).

    Returns the raw gyro prior ``R_{C0 C1}`` (for tracking) and, given the filter's ``bias``
    (:meth:`FusionPipeline.gyro_bias_estimate`), the bias-free rotation for the local BA;
    (None, None) when the gyro does not cover the interval.
    """
    R_II = gyro.rotation(t0_ns, t1_ns)
    if R_II is None:
        return None, None
    prior = camera_rotation_prior(R_II, R_IC)
    if bias is None:
        return prior, None
    return prior, bias_free_rotation(R_II, (t1_ns - t0_ns) * 1e-9, bias, gyro_noise_density, R_IC)


def _body_q_VC(q_VS: Array, A: Array | None) -> Array:
    """Return the camera body's orientation from a stabilised image's (R_VC = R_VS A)."""
    return q_VS if A is None else quat_normalize(quat_multiply(q_VS, rot_to_quat(A)))


def image_rotation_lookup(orientation: Trajectory, off_ns: int,
                          max_gap_ns: int = 20_000_000) -> Callable[[int], Array | None]:
    """
    Return ``A(t_ns)``: the image orientation's rotation (3x3) nearest to ``t_ns - off_ns``.

    ``t_ns`` is on the IMU clock, the orientation on the camera's; None when no sample is within
    ``max_gap_ns`` [ns].
    """
    t = orientation.t_ns
    R = quats_to_rots(orientation.q)

    def lookup(t_ns: int) -> Array | None:
        tc = t_ns - off_ns
        k = int(np.searchsorted(t, tc))
        best = min((i for i in (k - 1, k) if 0 <= i < len(t)), key=lambda i: abs(t[i] - tc))
        return R[best] if abs(int(t[best]) - tc) <= max_gap_ns else None

    return lookup


@dataclass
class FrameTiming:
    """Per-frame VO wall time [s] (for the statistics and the benchmark)."""

    vo_s: list[float] = field(default_factory=list)


class VisualInertialOdometry:
    """
    VO and fusion for offline runs: call :meth:`add_imu` and :meth:`add_image` in stamp order.

    ``camera`` holds ``T_BS`` (camera in the IMU) and the intrinsics; ``use_gyro_prior`` passes
    the integrated gyro rotation between frames to the VO. ``image_rotation(t_ns)``: for an
    electronically stabilised video, the rotation A (3x3) from camera-body into image
    coordinates at frame ``t_ns`` (GoPro IORI), or None; the VO then tracks the stabilised
    images, its prior is A0 R_C0C1 A1^T, and each pose goes to the filter as the camera body's
    (R_VC = R_VS A).
    """

    def __init__(self, options: PipelineOptions, noise: ImuNoise, camera: CameraConfig,
                 use_gyro_prior: bool = True,
                 image_rotation: Callable[[int], Array | None] | None = None) -> None:
        self.options = options
        self.camera = camera
        self.pipeline = FusionPipeline(options, noise, q_IC=camera.q_IC, p_IC=camera.p_IC)
        self.vo = VisualOdometry(CameraModel.from_config(camera), options.vo)
        self.gyro = GyroIntegrator()
        self.use_gyro_prior = use_gyro_prior
        self._R_IC = quat_to_rot(camera.q_IC)
        self._last_frame_ns: int | None = None
        self._last_A: Array | None = None
        self.image_rotation = image_rotation
        self.results: list[VoResult] = []
        self.timing = FrameTiming()

    def add_imu(self, sample: ImuSample) -> bool:
        """Add one IMU sample (False if the pipeline rejected it)."""
        ok = self.pipeline.add_imu(sample)
        if ok:
            self.gyro.add(sample.t_ns, sample.w)
        return ok

    def fused_q_VC(self, result: VoResult) -> Array:
        """Return the camera body's orientation [w,x,y,z] in V that ``result`` gave the filter."""
        meas = result.measurement()
        if meas is None:
            raise ValueError("the VO did not track this frame")
        A = self.image_rotation(result.t_ns) if self.image_rotation is not None else None
        return _body_q_VC(meas.q_VC, A)

    def add_image(self, image: NDArray[np.uint8], t_ns: int) -> VoResult:
        """Run the VO on one grey frame; a tracked pose goes to the filter (at its stamp)."""
        A = self.image_rotation(t_ns) if self.image_rotation is not None else None
        prior, gyro = None, None
        if self.use_gyro_prior and self._last_frame_ns is not None:
            bias = self.pipeline.gyro_bias_estimate() if self.options.vo.ba_gyro_prior else None
            prior, gyro = frame_rotations(self.gyro, self._last_frame_ns, t_ns, self._R_IC, bias,
                                          self.pipeline.noise.gyro_noise_density)
            if prior is not None and A is not None and self._last_A is not None:
                prior = self._last_A @ prior @ A.T  # between the stabilised images
                if gyro is not None:
                    gyro = gyro._replace(R_prev_cur=self._last_A @ gyro.R_prev_cur @ A.T)
        start = time.perf_counter()
        result = self.vo.process(image, t_ns, prior, gyro=gyro)
        self.timing.vo_s.append(time.perf_counter() - start)
        self._last_frame_ns, self._last_A = t_ns, A
        self.results.append(result)
        meas = result.measurement()
        if meas is not None:
            if A is not None:  # the stabilised image's pose -> the camera body's
                meas = dataclasses.replace(meas, q_VC=_body_q_VC(meas.q_VC, A))
            self.pipeline.add_vo(meas)
        return result
