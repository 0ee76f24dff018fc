"""
Options dataclasses: one per component, every field with its default and unit.

The ROS node declares its parameters from these; the offline tools read them from a YAML file
(``--config``) whose top-level keys are ``filter``, ``init`` and ``vo``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any


class OptionsError(ValueError):
    """An option has an invalid value; the message names it."""


# The largest angular rate and specific force any IMU sample may hold (per axis). Beyond them a
# sample is a sensor, driver or file fault, not motion: MEMS gyros saturate at 35-70 rad/s
# (2000-4000 deg/s), accelerometers at 160-4000 m/s^2 (16-400 g). The readers refuse a file
# with one (naming the line); the pipeline drops and counts one (FilterOptions.max_gyro_rad_s,
# max_accel_m_s2, these by default).
MAX_GYRO_RAD_S = 100.0  # [rad/s]
MAX_ACCEL_M_S2 = 5000.0  # [m/s^2]
# No option of the filter, the initialisation or the VO means anything beyond this magnitude
# in its unit; a value there (or inf, nan) is refused where it is set (a YAML file, a ROS
# parameter): an imu_noise_inflation of 1e200 overflowed the noise's square with a traceback.
MAX_OPTION_MAGNITUDE = 1e9
# A VO's unit: VO units per metre. Beyond this range it is a unit mistake (and its square or
# inverse leaves the floats: --initial-scale 1e300 overflowed with a traceback) [VO units/m]
MIN_SCALE, MAX_SCALE = 1e-6, 1e6


def scale_problem(value: float) -> str | None:
    """Say why ``value`` is no VO unit (VO units per metre), else None."""
    if not (math.isfinite(value) and MIN_SCALE <= value <= MAX_SCALE):
        return f"{value} is not a VO unit in [{MIN_SCALE:g}, {MAX_SCALE:g}] VO units per metre"
    return None


@dataclass
class ImuNoise:
    """Continuous-time IMU noise densities (Kalibr / EuRoC ``imu.yaml`` convention)."""

    accel_noise_density: float = 2.0e-3  # sigma_a [m/s^2/sqrt(Hz)] white accelerometer noise
    gyro_noise_density: float = 1.7e-4  # sigma_g [rad/s/sqrt(Hz)] white gyroscope noise
    accel_random_walk: float = 3.0e-3  # sigma_ba [m/s^3/sqrt(Hz)] accelerometer bias diffusion
    gyro_random_walk: float = 2.0e-5  # sigma_bg [rad/s^2/sqrt(Hz)] gyroscope bias diffusion
    rate_hz: float = 200.0  # nominal sample rate [Hz]

    def validate(self) -> None:
        """Raise OptionsError naming the first non-positive field."""
        _require_positive(self, "imu")


@dataclass
class FilterOptions:
    """ESKF options (see docs: state, noise, gating, delayed updates)."""

    gravity: float = 9.81  # magnitude of gravitational acceleration [m/s^2]
    imu_noise_inflation: float = 3.0  # multiplies every IMU density (datasheet figures are
    # optimistic for a moving platform; Kalibr advises inflating them) [-]
    scale_random_walk: float = 2.0e-3  # random walk of s = ln(lambda) [1/sqrt(s)] (with the
    # unit-wander model on: of the mean m that s wanders about)
    scale_wander_sigma: float = 0.0  # the VO's unit wanders about its mean: first-order
    # Gauss-Markov s - m with this stationary std (a monocular VO's scale drift is slow and
    # correlated, not white); 0 = off (s is a random walk) [-]
    scale_wander_tau_s: float = 30.0  # ... and this correlation time [s]
    vision_rollpitch_random_walk: float = 1.0e-4  # random walk of roll/pitch of q_VW [rad/sqrt(s)]
    vision_yaw_random_walk: float = 1.0e-3  # random walk of the yaw of q_VW when estimated
    vision_position_random_walk: float = 0.05  # random walk of p_VW when estimated, scaled
    # by lambda into VO units [m/sqrt(s)] (absorbs slow VO position drift)
    estimate_vision_rollpitch: bool = True  # estimate roll/pitch of q_VW (observable: gravity)
    estimate_vision_yaw: bool = False  # estimate yaw of q_VW (unobservable: keep False)
    estimate_vision_position: bool = True  # estimate p_VW as a slow random walk (VO drift)
    estimate_cam_rotation: bool = False  # estimate q_IC (camera-IMU rotation)
    estimate_cam_position: bool = False  # estimate p_IC (camera-IMU lever arm)
    estimate_time_offset: bool = True  # estimate the VO's clock offset td (a pose stamped t
    # shows the camera at IMU time t + td; on top of the camera's time_offset_s, which the
    # tools apply first): the pose is predicted td after its stamp, to first order in the
    # velocity and the turn rate, learned from the orientation, and let into the position as
    # it is learned (time_offset_position_sigma). Absolute pose updates only (ignored with
    # vo_relative). KITTI 00 as stamped (S-PTAM 113 ms early): final lambda <= 1.22 % from
    # 2.25 % without it
    sigma_time_offset0: float = 0.05  # initial std of td when estimated [s]
    time_offset_random_walk: float = 0.0  # random walk of td [s/sqrt(s)] (0: a constant)
    time_offset_position_sigma: float = 0.01  # td enters the predicted position (v td, and
    # the position's dependence on td in S) in proportion as its std falls from
    # sigma_time_offset0 to this, fully below it (Eskf.td_position_weight) [s]
    time_offset_hold_scale_sigma: float = 0.05  # td is held while the std of s = ln(lambda)
    # is above this: a lambda far off moves the attitude after the start, and the rotation's
    # transient would be taken for a clock offset (EuRoC V1_02 from lambda0 0.7x: fused ATE
    # 0.126 -> 0.119 m; KITTI 00 unchanged) [-]
    sigma_p0: float = 0.01  # initial position std [m]
    sigma_v0: float = 1.0  # initial velocity std [m/s] (with a configured lambda0 the VO's
    # velocity fit over its first second, which carries the VO's start-up transient)
    sigma_rollpitch0: float = 0.02  # initial roll/pitch std [rad]
    sigma_yaw0: float = 0.01  # initial yaw std [rad]
    sigma_ba0: float = 0.1  # initial accelerometer-bias std [m/s^2]
    sigma_bg0: float = 0.005  # initial gyro-bias std [rad/s]
    sigma_s0: float = 0.3  # initial std of s = ln(lambda) for a configured lambda0 [-]
    sigma_vision_rollpitch0: float = 0.02  # initial std of q_VW roll/pitch [rad]
    sigma_cam_rotation0: float = 0.01  # initial std of q_IC when estimated [rad]
    sigma_cam_position0: float = 0.02  # initial std of p_IC when estimated [m]
    vo_sigma_p: float = 0.1  # VO position noise [m], scaled by lambda into VO units
    vo_sigma_theta: float = 0.05  # VO orientation noise [rad] (covers slow VO heading drift)
    repivot: bool = False  # after each accepted pose the scale pivots about the camera there
    # (p_pivot moved, p_VW and P transformed: the same prediction), so a change of lambda
    # scales the VO's motion from here on, not the whole way back to the anchor
    vo_error_sigma: float = 0.0  # a VO's position error is correlated over seconds, not
    # white: a first-order Gauss-Markov state e_vo (in V) that each pose measures beside the
    # camera's position, with this stationary std [m], scaled by lambda into VO units; absolute
    # pose updates only; 0 = off (vo_sigma_p alone, white)
    vo_error_tau_s: float = 2.0  # ... and its correlation time [s]
    vo_rotation_error_sigma: float = 0.0  # the VO's orientation error, correlated over seconds:
    # a first-order Gauss-Markov rotation e_th (in V, left) that each pose's orientation
    # measures beside the camera's, with this stationary std [rad]; unlike a walk of q_VW's
    # tilt it leaves the positions alone, so the VO's slow tilt error does not tilt the IMU
    # (gravity into the acceleration); absolute pose updates only; 0 = off (vo_sigma_theta
    # alone, white)
    vo_rotation_error_tau_s: float = 10.0  # ... and its correlation time [s]
    use_vo_covariance: bool = False  # use the covariance supplied with each VO pose instead
    vo_relative: bool = False  # measure the VO's motion between consecutive poses (the
    # previous pose's state cloned) instead of each pose in V: the VO's accumulated drift and
    # its frame (q_VW, p_VW: not estimated then) drop out of the measurement
    vo_increment_sigma_p: float = 0.02  # ... noise of one increment's translation [m], scaled
    # by lambda into VO units
    vo_increment_sigma_theta: float = 0.005  # ... and of its rotation [rad]
    vo_increment_sigma_rel: float = 0.0  # ... plus this share of the step's length (in
    # quadrature with vo_increment_sigma_p): a VO's increment error grows with the motion [-]
    vo_increment_bias_sigma: float = 0.0  # ... the VO's velocity error, correlated over
    # vo_increment_bias_tau_s (a first-order Gauss-Markov state in the camera frame): its
    # stationary std [m/s] (0 = off: the increments' errors are white)
    vo_increment_bias_tau_s: float = 1.0  # ... and its correlation time [s]
    vo_relative_with_poses: bool = False  # with vo_relative, also apply each pose in V (the
    # vision frame estimated, vo_sigma_*) with lambda held: position and heading stay on the
    # VO's map, lambda comes from the increments only
    nis_gate_probability: float = 0.999  # chi-square gate on the update NIS (0 disables) [-]
    update_iterations: int = 1  # VO pose update: 1 = EKF, more = iterated EKF (re-linearised
    # at each iterate; a precise VO with a wide prior on lambda needs it) [-]
    max_consecutive_rejections: int = 5  # this many gated updates in a row -> re-anchor V [-]
    # (absolute pose updates: only when those poses agree with the filter's predictions up to
    # one similarity, see jump_is_coherent; else the VO is taken for faulty, not jumped)
    jump_min_ratio: float = 0.2  # ... that similarity's scale at least this (a VO frozen or
    # stuck at one value moves 0 while the filter moves) [-]
    jump_max_ratio: float = 5.0  # ... and at most this [-]
    jump_max_residual: float = 0.1  # ... and its RMS residual at most this share of the
    # poses' own RMS spread, plus 3 measurement sigmas [-]
    reanchor_sigma_s: float = 0.5  # std of s after the VO starts a new map (new unit), and
    # after a second re-anchor for persistent rejections within diverged_window_s [-]
    diverged_window_s: float = 10.0  # ... that window [s]
    reanchor_metric_sigma_s: float = 0.1  # ... when the new unit was measured from the
    # filter's own trajectory (the VO reports its initial frames) [-]
    buffer_duration_s: float = 5.0  # how far back a delayed VO pose may be applied [s]
    max_gyro_rad_s: float = MAX_GYRO_RAD_S  # an IMU sample with an angular rate beyond this
    # (any axis) is a fault, not motion: dropped and counted (imu_rejection_reasons) [rad/s]
    max_accel_m_s2: float = MAX_ACCEL_M_S2  # ... or with a specific force beyond this [m/s^2]

    def validate(self) -> None:
        """Raise OptionsError naming the first invalid field."""
        for name in ("gravity", "imu_noise_inflation", "vo_sigma_p", "vo_sigma_theta",
                     "max_gyro_rad_s", "max_accel_m_s2",
                     "vo_increment_sigma_p", "vo_increment_sigma_theta",
                     "sigma_p0", "sigma_v0", "sigma_rollpitch0", "sigma_yaw0", "sigma_ba0",
                     "sigma_bg0", "sigma_s0", "reanchor_sigma_s", "buffer_duration_s",
                     "reanchor_metric_sigma_s", "vo_increment_bias_tau_s", "vo_error_tau_s",
                     "vo_rotation_error_tau_s",
                     "sigma_time_offset0", "time_offset_hold_scale_sigma",
                     "time_offset_position_sigma"):
            _require(self, name, getattr(self, name) > 0.0, "must be > 0")
        _require(self, "scale_wander_tau_s", self.scale_wander_tau_s > 0.0, "must be > 0")
        for name in ("scale_random_walk", "scale_wander_sigma", "vo_increment_bias_sigma",
                     "vo_error_sigma", "vo_rotation_error_sigma",
                     "diverged_window_s",
                     "vo_increment_sigma_rel",
                     "vision_rollpitch_random_walk",
                     "vision_yaw_random_walk", "vision_position_random_walk",
                     "time_offset_random_walk"):
            _require(self, name, getattr(self, name) >= 0.0, "must be >= 0")
        _require(self, "nis_gate_probability", 0.0 <= self.nis_gate_probability < 1.0,
                 "must be in [0, 1)")
        _require(self, "jump_min_ratio", 0.0 < self.jump_min_ratio < 1.0, "must be in (0, 1)")
        _require(self, "jump_max_ratio", self.jump_max_ratio > 1.0, "must be > 1")
        _require(self, "jump_max_residual", self.jump_max_residual > 0.0, "must be > 0")
        _require(self, "max_consecutive_rejections", self.max_consecutive_rejections >= 1,
                 "must be >= 1")
        _require(self, "update_iterations", self.update_iterations >= 1, "must be >= 1")


@dataclass
class InitOptions:
    """Static initialisation and VO-IMU alignment (automatic lambda0)."""

    initial_scale: float = 0.0  # lambda0 [VO units / m]; 0 = automatic (VO-IMU alignment)
    static_window_s: float = 0.5  # IMU window tested for standstill at the start [s]
    static_gyro_std: float = 0.02  # max gyro std for standstill [rad/s]
    static_accel_std: float = 0.2  # max accelerometer std (norm and per axis) at rest [m/s^2]
    static_max_vo_rate: float = 0.005  # a standstill is dropped when VO poses inside its
    # window rotate faster than this: constant velocity looks still to an IMU [rad/s]
    align_min_window_s: float = 2.0  # shortest VO window for the automatic lambda0 [s]
    align_min_window_fixed_s: float = 4.0  # shortest window with a configured lambda0 [s]
    align_max_window_s: float = 15.0  # alignment accepted at this window length at the latest [s]
    align_target_rel_sigma: float = 0.1  # accept once std(lambda)/lambda is below this [-]
    align_sigma_inflation: float = 3.0  # initial std of s = inflation * alignment std [-]
    align_min_sigma_s: float = 0.3  # ... but never below this (the filter refines lambda) [-]
    align_position_sigma: float = 0.02  # VO position noise assumed by the alignment [m]
    align_velocity_sigma: float = 0.05  # IMU/VO-rotation velocity noise per keyframe step [m/s]
    align_keyframe_interval_s: float = 0.5  # spacing of the poses used by the alignment [s]
    align_vo_observed: bool = False  # solve the alignment with the VO displacements as the
    # observations and lambda on the IMU terms (no errors-in-variables bias from the VO's
    # noise; initialization.align_vo_observed); False: lambda^-1 on the VO displacements [-]
    vo_settle_s: float = 1.0  # automatic lambda0: VO poses this soon after the VO (re)starts
    # are not used (a VO's first frames carry its start-up transient) [s]
    vo_settle_fixed_s: float = 0.0  # the same with a configured lambda0 [s]
    refine_configured_scale: bool = True  # configured lambda0: run the filter over its start
    # window once, and start it from the lambda it has at the window's end (with the same
    # std, sigma_s0): the window's replayed records then follow the data, not lambda0
    align_max_residual: float = 0.05  # automatic lambda0 only if the fit's RMS is below [m]
    align_accel_bias_prior: float = 0.1  # std of the accel-bias prior in the alignment [m/s^2]
    align_min_displacement_m: float = 0.2  # VO window must move at least this (metric est.) [m]
    gyro_bias_from_vo: bool = True  # no standstill: fit the gyro bias (and, as a nuisance,
    # the VO's clock offset) to the VO's rotation increments over the alignment window from
    # vo_settle_s on (initialization.fit_gyro_bias; rotations carry no scale), for the
    # alignment and the filter start, its std align_sigma_inflation x the fit's (at least
    # sigma_bg0). A real gyro's bias is many sigma_bg0: EuRoC V1_02's ADIS16448 has 0.076 rad/s
    # about z, and from zero the filter's lambda went 38 % off from an exact lambda0
    gyro_bias_refit_growth: float = 1.5  # ... fitted again when that stretch has grown this
    # many times (or slid) since the last fit [-]
    scale_check_s: float = 20.0  # configured lambda0: for this long after the filter start the
    # free-lambda alignment over the data since then re-checks it, once, when it is confident
    # (as for the automatic lambda0); 0 = never [s]
    scale_check_sigmas: float = 0.5  # ... and the filter is started again from the alignment
    # when the running lambda is outside this many of the alignment's std [-]
    auto_check_s: float = 15.0  # automatic lambda0 (and a configured one after its re-check
    # restarted the filter): for this long after the first window pose the alignment over the
    # growing window re-checks the running filter, once, when it is auto_check_gain times more
    # precise than the one that started the filter; 0 = never [s]
    auto_check_gain: float = 2.0  # ... that many times smaller a relative std [-]
    auto_check_probability: float = 0.95  # ... and the filter starts again from it (late in
    # its window) when the two lambdas differ beyond this chi-square(1) quantile of their
    # combined variance [-]
    auto_check_restart_lag_s: float = 2.0  # ... at its last keyframe at least this long
    # before the window's end (the very last keyframe's velocity is the least held) [s]
    standstill_updates: bool = True  # before the VO starts: run the filter from the standstill
    # with zero-velocity updates while the IMU stays still (a parked truck gets odometry)
    zupt_sigma: float = 0.02  # zero-velocity update noise [m/s]
    zupt_interval_s: float = 0.1  # zero-velocity update period [s]
    moving_start_speed_sigma: float = 10.0  # no standstill at the start (the IMU moves from its
    # first samples): dead-reckon from v = 0 with this std until the alignment starts the
    # filter, so odometry never waits for the VO; 0 = publish nothing until then [m/s]
    moving_start_tilt_sigma: float = 0.05  # ... roll/pitch from the mean accelerometer over
    # static_window_s, with at least this std (0.05 rad = 0.5 m/s^2 of unmodelled acceleration)
    # [rad]

    def validate(self) -> None:
        """Raise OptionsError naming the first invalid field."""
        _require(self, "moving_start_speed_sigma", self.moving_start_speed_sigma >= 0.0,
                 "must be >= 0 (0 = off)")
        _require(self, "moving_start_tilt_sigma", self.moving_start_tilt_sigma > 0.0,
                 "must be > 0")
        _require(self, "initial_scale", self.initial_scale == 0.0
                 or scale_problem(self.initial_scale) is None,
                 f"must be 0 (auto) or in [{MIN_SCALE:g}, {MAX_SCALE:g}] VO units per metre")
        for name in ("static_window_s", "static_gyro_std", "static_accel_std", "static_max_vo_rate",
                     "align_min_window_s", "align_target_rel_sigma", "align_sigma_inflation",
                     "align_accel_bias_prior", "align_min_sigma_s", "align_position_sigma",
                     "align_max_residual", "align_velocity_sigma",
                     "align_keyframe_interval_s", "zupt_sigma", "zupt_interval_s"):
            _require(self, name, getattr(self, name) > 0.0, "must be > 0")
        _require(self, "align_max_window_s", self.align_max_window_s >= self.align_min_window_s,
                 "must be >= align_min_window_s")
        _require(self, "align_min_window_fixed_s", self.align_min_window_fixed_s > 0.0,
                 "must be > 0")
        _require(self, "gyro_bias_refit_growth", self.gyro_bias_refit_growth >= 1.0,
                 "must be >= 1")
        _require(self, "vo_settle_s", self.vo_settle_s >= 0.0, "must be >= 0")
        _require(self, "scale_check_s", self.scale_check_s >= 0.0, "must be >= 0 (0 = never)")
        _require(self, "scale_check_sigmas", self.scale_check_sigmas > 0.0, "must be > 0")
        _require(self, "auto_check_s", self.auto_check_s >= 0.0, "must be >= 0 (0 = never)")
        _require(self, "auto_check_gain", self.auto_check_gain >= 1.0, "must be >= 1")
        _require(self, "auto_check_restart_lag_s", self.auto_check_restart_lag_s >= 0.0,
                 "must be >= 0")
        _require(self, "auto_check_probability", 0.0 < self.auto_check_probability < 1.0,
                 "must be in (0, 1)")


@dataclass
class VoOptions:
    """Monocular ORB visual odometry (vio_ros.core.vo); pixel thresholds at full resolution."""

    max_features: int = 400  # tracked features kept per frame [-]
    fast_threshold: int = 7  # FAST corner threshold; low, so the weak but stable corners of a
    # road or a facade are found beside the strong ones of tree crowns [grey levels]
    min_feature_distance_px: float = 12.0  # new features this far from tracked ones and from
    # each other [px]
    detect_grid_px: float = 48.0  # new corners are taken in rounds over cells of this size
    # (the best of every cell first): features spread over the whole image [px]
    helper_threads: bool = True  # two helper threads for OpenCV work that can run meanwhile:
    # a keyframe's FAST corners while its descriptor check, triangulation and local BA run, and
    # an initialisation's later robust estimators side by side (when its first falls short).
    # The same results either way (False: all in the caller's thread) [-]
    klt_window_px: int = 11  # KLT window edge; 11 rather than VINS-Fusion's 21: one KLT call
    # 2-3x faster, the worlds matrix's 32 runs all within 3 % (mean final lambda 1.00 -> 0.75 %,
    # mean VO ATE 0.19 -> 0.16 % of the path), KITTI 06's ATE 0.20 -> 0.15 % (README) [px]
    klt_levels: int = 3  # KLT pyramid levels above the base [-]
    klt_max_fb_error_px: float = 1.0  # a track must return this close to its start when
    # tracked back (forward-backward check; 0 turns it off) [px]
    klt_back_levels: int = 3  # pyramid levels above the base for that check. It starts at the
    # track's start, so it needs no coarse levels for a large motion; 1 (VINS-Fusion) saves 8 %
    # of the VO's time on KITTI 06 but raised the worlds matrix's VO ATE by 43 % (8 cases) [-]
    init_min_parallax_px: float = 10.0  # median rotation-compensated flow before a two-view
    # init is tried; the triangulation angles are the real test (a slow start in a wide street
    # reaches 10 px 0.5 s before 20 px) [px]
    init_min_points: int = 80  # triangulated points needed to initialise [-]
    init_min_angle_deg: float = 1.0  # median triangulation angle needed to initialise [deg]
    init_max_homography_ratio: float = 0.6  # wait while S_H / (S_H + S_E) is above this [-]
    init_accept_inlier_ratio: float = 0.95  # the essential matrix's later estimators are not
    # run once a model explains this fraction of the tracks (they could add at most the rest):
    # USAC alone, 3.5 ms, instead of RANSAC's 10 and LMedS's 18 more on KITTI 06 (1: all run) [-]
    init_max_frames: int = 40  # restart the reference frame after this many frames [-]
    ransac_threshold_px: float = 1.5  # essential/PnP RANSAC inlier threshold [px]
    min_tracked_points: int = 25  # fewer PnP inliers than this -> lost [-]
    relocalize_max_s: float = 1.0  # after a loss the VO keeps the lost map this long and tries,
    # on every frame, to find it again (its points projected from the dead-reckoned pose, matched
    # by ORB descriptor, PnP): found, it goes on in the same map and unit. A new map's
    # initialisation runs meanwhile; whichever succeeds first wins (0: a new map only) [s]
    relocalize_min_ratio: float = 0.35  # PnP inliers a map found again needs, as a fraction of
    # the mapped tracks of the last frame tracked (and at least min_tracked_points): on a
    # rendered street after 0.4 s of black frames it was found with 34 of ~155 and lost again
    # on the next frame [-]
    keyframe_min_tracked_ratio: float = 0.5  # keyframe when mapped tracks fall below this
    # fraction of those at the last keyframe; 0.5 rather than 0.7: KITTI 06's wide forward
    # view loses ~17 % of its mapped tracks a frame, so 0.7 made a keyframe every 2.1 frames
    # (24 in 51; now 18, EISATS 60 -> 42 in 251) and the VO 1.2-1.3x ORB's time there (now
    # about 1.0x); the worlds matrix's 32 runs all within 3 % either way (worst / mean final lambda
    # 2.50 / 0.77 -> 1.62 / 0.67 %, mean VO ATE 0.150 -> 0.144 % of the path; README) [-]
    keyframe_min_mapped: int = 50  # ... or when fewer mapped tracks than this are left
    # (twice min_tracked_points: new points before PnP runs short; KITTI 06 after a found map
    # went 62 -> 36 -> 32 -> 26 PnP inliers and was lost before the ratio asked) [-]
    keyframe_parallax_px: float = 25.0  # ... or the median flow since it exceeds this [px]
    keyframe_max_frames: int = 15  # ... or after this many frames [-]
    triangulation_min_angle_deg: float = 1.0  # new map points need this parallax; larger
    # values cut the long-drive scale drift (the noise that passes a low test biases depths
    # low) but start the map with fewer points (config/malaga.yaml: 1.5) [deg]
    multi_view_points: bool = False  # give a new point every keyframe view of its track (more
    # BA constraints: much less scale drift on long drives; the first seconds' scale is
    # noisier, so the default keeps two-view points)
    max_reprojection_px: float = 2.0  # map points above this after BA are culled [px]
    descriptor_max_distance: int = 70  # KLT tracks whose ORB descriptor moved farther than
    # this Hamming distance from the map point's are dropped at keyframes [bits]
    ba_window: int = 6  # keyframes in the local bundle adjustment [-]
    ba_fixed: int = 2  # oldest keyframes of the window held fixed (gauge and scale) [-]
    ba_every_keyframes: int = 1  # the local BA runs at every this many keyframes (the window
    # still slides at each): 2 makes KITTI 06 about 8 % faster, but the KITTI 00 and V1_01
    # renders' lambda and ATE worse (README) [-]
    ba_max_iterations: int = 5  # Levenberg-Marquardt iterations per local BA (bounded, so
    # tracking never stalls) [-]
    ba_cost_tolerance: float = 1e-6  # ... or fewer, once a step lowers the cost by less than
    # this fraction of it [-]
    ba_gyro_prior: bool = True  # the local BA holds each keyframe's rotation from the previous
    # one to the gyro's (its bias removed by the running filter; none before it runs), weighted by
    # that rotation's error as the caller states it: the window's rotations, hence the VO frame's
    # tilt against gravity, then drift no faster than the gyro's bias (the worlds matrix: largest
    # tilt 4.1 -> 2.4 deg; off in config/euroc.yaml: the MAV's vibrating IMU made V1_01 worse)
    ba_gyro_prior_min_sigma_rad: float = 3e-4  # the priors' error is taken as at least this,
    # worth one pixel of reprojection error per this many radians (1e-3: worlds' final lambda up
    # to 3.42 %, 3e-4: 2.67 %) [rad]
    reuse_map_points: bool = False  # keep points that left the BA window and find them again
    # at keyframes (projection + ORB descriptor): revisited places hold the map's unit [-]
    reuse_max_points: int = 5000  # retired points kept for that, oldest dropped first [-]
    reuse_radius_px: float = 3.0  # search radius around a retired point's projection: a point
    # that moved more than this against the current pose is a drifted map, not one to hold [px]
    reuse_min_keyframes: int = 0  # ... retired at least this many keyframes ago [-]
    reuse_min_views: int = 3  # ... seen by at least this many keyframes of one BA window [-]
    reuse_max_distance: int = 50  # ORB Hamming distance accepted for a revived point [bits]
    ground_scale: bool = False  # hold the map's unit with the road (a camera rigidly mounted on
    # a ground vehicle): at each keyframe a plane is fit to the map points below the camera and
    # the local map is rescaled about the camera towards the height it had over the first
    # keyframes (config/malaga.yaml: on) [-]
    ground_camera_pitch_deg: float = 0.0  # the camera looks this far down from the road's plane
    # (0: optical axis parallel to the road, the road's normal along the camera's +y) [deg]
    ground_max_tilt_deg: float = 10.0  # a fitted road normal must be this close to it [deg]
    ground_inlier_ratio: float = 0.03  # road inliers within this fraction of the height [-]
    ground_min_points: int = 15  # road inliers a keyframe's fit needs [-]
    ground_reference_keyframes: int = 5  # fits whose median height is the reference [-]
    ground_gain: float = 0.05  # fraction of the height's log error corrected per keyframe: a
    # fit's height is noisy (5-10 %), the drift it corrects slow (rendered KITTI 00: 0.2 held the
    # unit within +-3 % per 5 s, 0.05 within +-2.5 % per 20 s and a better lambda) [-]
    ground_max_step: float = 0.02  # largest rescaling of one keyframe [-]
    ground_max_deviation: float = 0.15  # fits farther than this from the reference height are
    # something else (a crossing road at another level, a ramp) and ignored [-]
    ground_max_depth_ratio: float = 15.0  # road points used up to this many heights ahead [-]
    pixel_sigma: float = 1.0  # reprojection noise for the pose covariance [px]
    covariance_inflation: float = 4.0  # multiplies the PnP covariance (ignores map error) [-]

    def validate(self) -> None:
        """Raise OptionsError naming the first invalid field."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("reuse_min_keyframes", "klt_max_fb_error_px", "klt_back_levels",
                          "relocalize_max_s"):
                _require(self, f.name, value >= 0, "must be >= 0")
            elif f.name == "ground_camera_pitch_deg":
                _require(self, f.name, abs(value) < 80.0, "must be within (-80, 80)")
            elif not isinstance(value, bool):
                _require(self, f.name, value > 0, "must be > 0")
        _require(self, "ba_fixed", self.ba_fixed < self.ba_window, "must be < ba_window")
        _require(self, "ba_every_keyframes", self.ba_every_keyframes >= 1, "must be >= 1")
        _require(self, "keyframe_min_tracked_ratio", self.keyframe_min_tracked_ratio < 1.0,
                 "must be < 1")
        _require(self, "init_max_homography_ratio", self.init_max_homography_ratio <= 1.0,
                 "must be <= 1")
        _require(self, "relocalize_min_ratio", self.relocalize_min_ratio <= 1.0, "must be <= 1")
        _require(self, "init_accept_inlier_ratio", self.init_accept_inlier_ratio <= 1.0,
                 "must be <= 1")
        _require(self, "ground_max_step", self.ground_max_step < 0.5, "must be < 0.5")
        _require(self, "ground_inlier_ratio", self.ground_inlier_ratio < 1.0, "must be < 1")
        _require(self, "ground_max_tilt_deg", self.ground_max_tilt_deg < 90.0, "must be < 90")


@dataclass
class PipelineOptions:
    """Everything the fusion pipeline needs, as one object."""

    filter: FilterOptions = field(default_factory=FilterOptions)
    init: InitOptions = field(default_factory=InitOptions)
    vo: VoOptions = field(default_factory=VoOptions)

    def validate(self) -> None:
        """Validate every component."""
        self.filter.validate()
        self.init.validate()
        self.vo.validate()


def _require(obj: object, name: str, ok: bool, what: str) -> None:
    if not ok:
        section = type(obj).__name__
        raise OptionsError(f"{section}.{name} = {getattr(obj, name)!r}: {what}")


def _require_positive(obj: object, section: str) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if not (isinstance(value, (int, float)) and value > 0.0):
            raise OptionsError(f"{section}.{f.name} = {value!r}: must be a number > 0")


def apply_overrides(obj: Any, values: dict[str, Any], where: str) -> None:
    """
    Set dataclass fields of ``obj`` from ``values``, checking names and types.

    ``where`` names the source (file and section) in error messages.
    """
    known = {f.name: f for f in fields(obj)}
    for key, value in values.items():
        if key not in known:
            raise OptionsError(f"{where}: unknown option '{key}' (known: {', '.join(known)})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise OptionsError(f"{where}.{key}: expected a mapping")
            apply_overrides(current, value, f"{where}.{key}")
            continue
        if isinstance(current, bool):
            if not isinstance(value, bool):
                raise OptionsError(f"{where}.{key} = {value!r}: expected true/false")
        elif isinstance(current, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise OptionsError(f"{where}.{key} = {value!r}: expected an integer")
        elif isinstance(current, float):
            if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
                with contextlib.suppress(ValueError):
                    value = float(value)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise OptionsError(f"{where}.{key} = {value!r}: expected a number")
            value = float(value)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and not (
                math.isfinite(value) and abs(value) <= MAX_OPTION_MAGNITUDE):
            raise OptionsError(f"{where}.{key} = {value!r}: expected a finite number within "
                               f"+-{MAX_OPTION_MAGNITUDE:g} (a typo or a unit mistake)")
        setattr(obj, key, value)


def to_yaml(options: PipelineOptions) -> str:
    """Render the option set as a ``--config`` YAML (every field, with its value)."""
    lines = ["# vio_ros options (vio_fuse/vio_sweep --config); units in vio_ros/core/options.py"]
    for section in fields(options):
        lines.append(f"{section.name}:")
        obj = getattr(options, section.name)
        for f in fields(obj):
            value = getattr(obj, f.name)
            if isinstance(value, bool):
                text = "true" if value else "false"
            elif isinstance(value, float):
                text = repr(value)
                if "e" in text and "." not in text.split("e")[0]:  # YAML 1.1 needs 1.0e-05
                    text = text.replace("e", ".0e", 1)
            else:
                text = repr(value)
            lines.append(f"  {f.name}: {text}")
    return "\n".join(lines) + "\n"
