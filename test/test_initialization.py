"""Standstill detection and the VO-IMU alignment (automatic lambda0)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from vio_ros.core.eskf import ImuSample
from vio_ros.core.initialization import (
    align,
    align_vo_observed,
    detect_static,
    fit_gyro_bias,
    world_from_vision,
)
from vio_ros.core.io.formats import ImuData
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import ImuNoise, InitOptions
from vio_ros.core.sim.imu_synth import (
    R_CB_KITTI,
    SynthOptions,
    VoSimOptions,
    builtin_drive,
    simulate_vo,
    synthesize_imu,
)


def drive(noise_free: bool, vo_noise: float) -> tuple[ImuData, list[PoseMeasurement], np.ndarray]:
    body = builtin_drive(20.0, 200.0, seed=2, standstill_s=0.0)
    imu, truth = synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=200.0,
                                                               noise_free=noise_free))
    T = np.eye(4)
    T[:3, :3] = R_CB_KITTI.T
    T[:3, 3] = [0.8, 0.1, 1.2]
    vo = simulate_vo(truth, T, VoSimOptions(scale=2.0, sigma_p=vo_noise,
                                            sigma_theta=vo_noise / 10, seed=4))
    poses = [PoseMeasurement(int(t), p, q) for t, p, q in zip(vo.t_ns, vo.p, vo.q)]
    return imu, poses, T


def drive_truth() -> Any:
    """Return the body truth (at the IMU stamps) of :func:`drive`'s trajectory."""
    body = builtin_drive(20.0, 200.0, seed=2, standstill_s=0.0)
    return synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=200.0, noise_free=True))[1]


SOLVERS = pytest.mark.parametrize("solve", [align, align_vo_observed],
                                  ids=["vo_regressor", "vo_observed"])


@SOLVERS
def test_alignment_recovers_scale_and_gravity_exactly_without_noise(solve: Any) -> None:
    imu, poses, T = drive(True, 0.0)
    from vio_ros.core.geometry import rot_to_quat

    a = solve(list(imu.samples()), poses[30:70], q_IC=rot_to_quat(T[:3, :3]), p_IC=T[:3, 3],
              b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1)
    assert a is not None
    assert abs(a.scale - 2.0) < 1e-3
    # gravity's direction in V (its norm holds by construction): the VO's frame V is the
    # camera's at the first simulated pose, so g_V = R_CW g_W there
    from vio_ros.core.geometry import quat_to_rot

    truth = drive_truth()
    k = int(np.argmin(np.abs(truth.t_ns - poses[30].t_ns)))
    R_VI = quat_to_rot(poses[30].q_VC) @ T[:3, :3].T  # V from the IMU at a pose
    R_WI = quat_to_rot(truth.q[k])
    g_true = R_VI @ R_WI.T @ np.array([0.0, 0.0, -9.81])
    angle = np.degrees(np.arccos(np.clip(a.g_V @ g_true / 9.81**2, -1, 1)))
    assert angle < 0.05, angle
    assert np.linalg.norm(a.b_a) < 1e-3


@SOLVERS
def test_alignment_gives_the_velocity_at_every_keyframe(solve: Any) -> None:
    """keyframe_v_V (metric, in V) are the body's velocities at the poses the solve kept."""
    from vio_ros.core.geometry import quat_to_rot, rot_to_quat

    imu, poses, T = drive(True, 0.0)
    window = poses[30:71]
    a = solve(list(imu.samples()), window, q_IC=rot_to_quat(T[:3, :3]), p_IC=T[:3, 3],
              b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1, keyframe_interval_s=0.5)
    assert a is not None and a.keyframe_ns is not None and a.keyframe_v_V is not None
    # the solve keeps poses 0.5 s apart, from the first; v0_V is the first keyframe's
    assert a.keyframe_ns[0] == window[0].t_ns and len(a.keyframe_ns) == len(a.keyframe_v_V)
    assert np.all(np.diff(a.keyframe_ns) >= 499_000_000) and len(a.keyframe_ns) >= 4
    assert np.array_equal(a.v0_V, a.keyframe_v_V[0])
    truth = drive_truth()

    def v_true_in_V(t_ns: int) -> np.ndarray:
        pose = next(p for p in window if p.t_ns == t_ns)
        k = int(np.argmin(np.abs(truth.t_ns - t_ns)))
        v_W = (truth.p[k + 1] - truth.p[k - 1]) / ((truth.t_ns[k + 1] - truth.t_ns[k - 1]) * 1e-9)
        R_VW = quat_to_rot(pose.q_VC) @ T[:3, :3].T @ quat_to_rot(truth.q[k]).T
        return np.asarray(R_VW @ v_W)

    for v, t in zip(a.keyframe_v_V, a.keyframe_ns):
        true = v_true_in_V(int(t))
        assert np.linalg.norm(true) > 1.0  # moving
        assert np.linalg.norm(v - true) < 0.02, (v, true)


@SOLVERS
def test_alignment_sigma_is_honest_with_noise(solve: Any) -> None:
    imu, poses, T = drive(False, 0.02)
    from vio_ros.core.geometry import rot_to_quat

    errors = []
    for start in range(10, 110, 20):
        a = solve(list(imu.samples()), poses[start:start + 40], q_IC=rot_to_quat(T[:3, :3]),
                  p_IC=T[:3, 3], b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1)
        assert a is not None
        errors.append((a.scale - 2.0) / a.scale_sigma)
    assert np.sqrt(np.mean(np.square(errors))) < 3.0, errors


@SOLVERS
def test_alignment_refuses_a_degenerate_window(solve: Any) -> None:
    imu, poses, _ = drive(True, 0.0)
    assert solve(list(imu.samples()), poses[:2], q_IC=np.array([1.0, 0, 0, 0]),
                 p_IC=np.zeros(3), b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1) is None


def test_static_detection() -> None:
    rng = np.random.default_rng(0)
    still = [ImuSample(k * 5_000_000, rng.normal(0, 0.002, 3) + [0.01, 0, 0],
                       rng.normal(0, 0.02, 3) + [0.5, 0.0, 9.797]) for k in range(100)]
    s = detect_static(still, InitOptions(), 9.81)
    assert s is not None
    np.testing.assert_allclose(s.gyro_bias, [0.01, 0, 0], atol=2e-3)
    accel_ramp = [ImuSample(k * 5_000_000, np.zeros(3), np.array([k * 0.02, 0.0, 9.81]))
                  for k in range(100)]
    assert detect_static(accel_ramp, InitOptions(), 9.81) is None  # constant-ish accel ramp
    turning = [ImuSample(k * 5_000_000, np.array([0, 0, 0.3 * np.sin(k / 10)]),
                         np.array([0, 0, 9.81])) for k in range(100)]
    assert detect_static(turning, InitOptions(), 9.81) is None


def test_world_from_vision_levels_gravity_and_zeroes_the_heading() -> None:
    g_V = np.array([1.0, -9.0, 3.0])
    g_V *= 9.81 / np.linalg.norm(g_V)
    R_VI0 = np.eye(3)
    R_WV = world_from_vision(g_V, R_VI0)
    np.testing.assert_allclose(R_WV @ g_V, [0, 0, -9.81], atol=1e-9)
    x_body = R_WV @ R_VI0[:, 0]
    assert abs(np.arctan2(x_body[1], x_body[0])) < 1e-9


@SOLVERS
def test_alignment_gravity_sigma_is_honest_with_noise(solve: Any) -> None:
    """No standstill: the gravity direction's std covers its error; 0 when gravity is given."""
    from vio_ros.core.geometry import rot_to_quat

    imu0, poses0, T = drive(True, 0.0)
    q_IC = rot_to_quat(T[:3, :3])
    exact = align(list(imu0.samples()), poses0[30:70], q_IC=q_IC, p_IC=T[:3, 3],
                  b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1)
    assert exact is not None
    g_true = exact.g_V / np.linalg.norm(exact.g_V)  # the same V frame (same VO seed)
    imu, poses, _ = drive(False, 0.02)
    ratios = []
    for start in range(10, 110, 20):
        a = solve(list(imu.samples()), poses[start:start + 40], q_IC=q_IC, p_IC=T[:3, 3],
                  b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1)
        assert a is not None and 0.0 < a.gravity_sigma < 0.1
        err = float(np.arccos(np.clip(a.g_V @ g_true / 9.81, -1.0, 1.0)))
        ratios.append(err / a.gravity_sigma)
    # the angle is the norm of two axes: sqrt(2) sigma on average when honest
    assert np.sqrt(np.mean(np.square(ratios))) < 3.0, ratios
    given = solve(list(imu.samples()), poses[10:50], q_IC=q_IC, p_IC=T[:3, 3], b_g=np.zeros(3),
                  gravity=9.81, accel_bias_prior=0.1, g_V_fixed=exact.g_V)
    assert given is not None and given.gravity_sigma == 0.0


def test_vo_noise_biases_lambda_as_a_regressor_not_as_the_observation() -> None:
    """
    Errors in variables: the VO's noise inflates lambda when the VO displacement is a regressor.

    20 windows of 6 s (0.5 s keyframes), VO noise 0.05: measured +78 % mean error with
    :func:`align`, +0.7 % with :func:`align_vo_observed`; the latter also with a known lambda
    and gravity returns the velocity and bias it was given.
    """
    from vio_ros.core.geometry import rot_to_quat

    imu, poses, T = drive(False, 0.05)
    q = rot_to_quat(T[:3, :3])
    errs: dict[str, list[float]] = {"regressor": [], "observed": []}
    for start in range(0, 140, 7):
        for key, solve in (("regressor", align), ("observed", align_vo_observed)):
            a = solve(list(imu.samples()), poses[start:start + 60], q_IC=q, p_IC=T[:3, 3],
                      b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1,
                      keyframe_interval_s=0.5)
            assert a is not None
            errs[key].append(a.scale / 2.0 - 1.0)
    assert np.mean(errs["regressor"]) > 0.3
    observed = np.array(errs["observed"])
    assert abs(np.mean(observed)) < max(0.03, 3 * np.std(observed) / np.sqrt(len(observed)))
    free = align_vo_observed(list(imu.samples()), poses[30:90], q_IC=q, p_IC=T[:3, 3],
                             b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1)
    assert free is not None
    fixed = align_vo_observed(list(imu.samples()), poses[30:90], q_IC=q, p_IC=T[:3, 3],
                              b_g=np.zeros(3), gravity=9.81, accel_bias_prior=0.1,
                              fixed_scale=free.scale, g_V_fixed=free.g_V)
    assert fixed is not None and fixed.scale_sigma == 0.0
    np.testing.assert_allclose(fixed.v0_V, free.v0_V, atol=1e-6)
    np.testing.assert_allclose(fixed.b_a, free.b_a, atol=1e-6)


def test_preintegration_cache_gives_the_uncached_alignment() -> None:
    # the pipeline keeps the IMU pairs of its last alignment for the next (the window grows)
    from vio_ros.core.geometry import rot_to_quat

    imu, poses, T = drive(False, 0.02)
    kw: dict[str, Any] = {"q_IC": rot_to_quat(T[:3, :3]), "p_IC": T[:3, 3], "b_g": np.zeros(3),
                          "gravity": 9.81, "accel_bias_prior": 0.1}
    cache: dict[Any, Any] = {}
    samples = list(imu.samples())
    for end in (40, 50, 60):
        cached = align(samples, poses[10:end], preintegration_cache=cache, **kw)
        plain = align(samples, poses[10:end], **kw)
        assert cached is not None and plain is not None
        assert cached.scale == plain.scale and np.array_equal(cached.g_V, plain.g_V)
        assert len(cache) == end - 11  # this call's pairs only
    other = align(samples, poses[10:60], preintegration_cache=cache,
                  **{**kw, "b_g": np.full(3, 1e-3)})  # another gyro bias: nothing reused
    plain = align(samples, poses[10:60], **{**kw, "b_g": np.full(3, 1e-3)})
    assert other is not None and plain is not None and other.scale == plain.scale


def test_gyro_bias_fit_recovers_the_bias_from_the_vo_rotations() -> None:
    """Rotations carry no scale: the VO's increments against the gyro's give its bias."""
    from vio_ros.core.geometry import quat_multiply, rot_to_quat, so3_exp

    imu, poses, T = drive(True, 0.0)
    b = np.array([0.03, -0.02, 0.076])  # EuRoC V1_02's ADIS16448 has 0.076 rad/s about z
    biased = ImuData(imu.t_ns, imu.w + b, imu.a)
    q_IC = rot_to_quat(T[:3, :3])
    window = poses[20:100]
    fit = fit_gyro_bias(list(biased.samples()), window, q_IC=q_IC)
    assert fit is not None and fit.pairs == len(window[::5]) - 1
    assert np.abs(fit.b_g - b).max() < 2e-4, fit.b_g
    assert fit.residual_rms_rad < 1e-3 and fit.t_ns == window[::5][-1].t_ns
    # the camera-IMU rotation matters: without it the rotations do not fit
    wrong = fit_gyro_bias(list(biased.samples()), window, q_IC=np.array([1.0, 0, 0, 0]))
    assert wrong is not None and wrong.residual_rms_rad > 0.01
    assert np.abs(wrong.b_g - b).max() > 2e-3
    # one VO glitch (a pose turned 0.1 rad) is left out, the bias stays
    kf = window[::5]
    bad = kf[6]
    turned = PoseMeasurement(bad.t_ns, bad.p_VC,
                             quat_multiply(bad.q_VC, rot_to_quat(so3_exp(np.array([0.1, 0, 0])))))
    glitchy = [turned if p is bad else p for p in kf]
    fit = fit_gyro_bias(list(biased.samples()), glitchy, q_IC=q_IC, keyframe_interval_s=0.0)
    assert fit is not None and fit.pairs == len(kf) - 3
    assert np.abs(fit.b_g - b).max() < 2e-4
    # too few poses, or an IMU that does not span them: no fit
    assert fit_gyro_bias(list(biased.samples()), window[:12], q_IC=q_IC) is None
    late = [s for s in biased.samples() if s.t_ns > window[10].t_ns]
    assert fit_gyro_bias(late, window, q_IC=q_IC) is None


def test_gyro_bias_fit_sigma_is_honest_for_drifting_vo_rotations() -> None:
    """
    The fit's std treats the pairs' residuals as independent.

    That holds for a VO whose rotation error drifts in V (a random walk: white increments); for
    white pose errors (consecutive pairs share a pose) it is wider than the error.
    """
    from vio_ros.core.geometry import quat_multiply, rot_to_quat, so3_exp

    b = np.array([-0.01, 0.02, 0.05])
    z_walk: list[float] = []
    z_white: list[float] = []
    for seed in range(8):
        body = builtin_drive(20.0, 200.0, seed=seed, standstill_s=0.0)
        imu, truth = synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=200.0,
                                                                   noise_free=True))
        T = np.eye(4)
        T[:3, :3] = R_CB_KITTI.T
        samples = list(ImuData(imu.t_ns, imu.w + b, imu.a).samples())
        q_IC = rot_to_quat(T[:3, :3])
        exact = simulate_vo(truth, T, VoSimOptions(scale=2.0, sigma_p=0.0, sigma_theta=0.0))
        rng = np.random.default_rng(seed)
        walk = np.cumsum(rng.normal(0.0, 0.001, (len(exact.t_ns), 3)), axis=0)
        white = rng.normal(0.0, 0.002, (len(exact.t_ns), 3))
        for errs, z in ((walk, z_walk), (white, z_white)):
            # the error in V (a VO's rotation drifts in its own frame)
            poses = [PoseMeasurement(int(t), p, quat_multiply(rot_to_quat(so3_exp(e)), q))
                     for t, p, q, e in zip(exact.t_ns, exact.p, exact.q, errs)]
            fit = fit_gyro_bias(samples, poses[20:120], q_IC=q_IC)
            assert fit is not None
            z.extend((fit.b_g - b) / np.sqrt(np.diag(fit.covariance)))
    zw, zn = np.array(z_walk), np.array(z_white)
    # 24 normalised errors each: a drift's within its two-sided 95 % band of RMS 1
    assert np.abs(zw).max() < 3.5 and 0.6 < float(np.sqrt(np.mean(zw**2))) < 1.4, zw
    # white errors: well inside (conservative), never outside
    assert float(np.sqrt(np.mean(zn**2))) < 0.6, zn


def test_gyro_bias_fit_solves_the_vo_clock_offset_with_it() -> None:
    """A VO stamped early shows turns late: without td in the fit that goes into the bias."""
    from vio_ros.core.geometry import rot_to_quat
    from vio_ros.core.sim.imu_synth import forward_camera_T_BS, rotation_dance

    b = np.array([0.01, -0.02, 0.03])
    imu, truth = synthesize_imu(rotation_dance(30.0, 200.0, 0), ImuNoise(),
                                SynthOptions(rate_hz=200.0, noise_free=True))
    T = forward_camera_T_BS()
    vo = simulate_vo(truth, T, VoSimOptions(scale=2.0, sigma_p=0.0, sigma_theta=0.0))
    samples = list(ImuData(imu.t_ns, imu.w + b, imu.a).samples())
    q_IC = rot_to_quat(T[:3, :3])
    for td in (0.0, 0.08):
        shift = int(td * 1e9)  # the pose of IMU time t stamped t - td
        poses = [PoseMeasurement(int(t) - shift, p, q)
                 for t, p, q in zip(vo.t_ns, vo.p, vo.q)][30:110]
        fit = fit_gyro_bias(samples, poses, q_IC=q_IC)
        assert fit is not None
        assert fit.time_offset_s == pytest.approx(td, abs=0.005), fit.time_offset_s
        assert fit.time_offset_sigma_s < 0.02
        assert np.abs(fit.b_g - b).max() < 2e-3, (td, fit.b_g)
    # with td held at 0 (a prior of 1 us) the same offset biases the fit
    held = fit_gyro_bias(samples, poses, q_IC=q_IC, time_offset_sigma_s=1e-6)
    assert held is not None
    assert np.abs(held.b_g - b).max() > 5e-3, held.b_g


def test_standstill_needs_ten_samples_and_a_steady_specific_force_norm() -> None:
    """
    Ten samples at least; a norm that varies is motion even when no axis varies enough alone.

    Gravity along the diagonal, its magnitude oscillating with std 0.3 m/s^2 (the limit 0.2):
    each axis varies by 0.3 / sqrt(3) = 0.17 m/s^2, under the per-axis limit.
    """
    g = np.ones(3) / np.sqrt(3.0)

    def samples(n: int, amp: float) -> list[ImuSample]:
        wave = amp * np.sqrt(2.0) * np.sin(np.arange(n) * 0.7)  # std amp
        return [ImuSample(k * 5_000_000, np.zeros(3), (9.81 + wave[k]) * g) for k in range(n)]

    assert detect_static(samples(200, 0.0), InitOptions(), 9.81) is not None
    assert detect_static(samples(9, 0.0), InitOptions(), 9.81) is None
    shaking = samples(200, 0.3)
    a = np.array([s.a for s in shaking])
    assert np.max(np.std(a, axis=0)) < 0.2 < np.std(np.linalg.norm(a, axis=1))
    assert detect_static(shaking, InitOptions(), 9.81) is None
