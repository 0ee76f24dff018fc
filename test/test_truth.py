"""The ground-truth plausibility check (speed jumps a synthesised IMU would inherit)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vio_ros.core.evaluation.fusion import segment
from vio_ros.core.evaluation.sweep import SweepCase, run_case, summarize
from vio_ros.core.evaluation.truth import (
    HeldRateOptions,
    SpeedJumpOptions,
    clean_windows,
    gyro_disagreement,
    held_rates,
    speed_jumps,
)
from vio_ros.core.geometry import quat_multiply, quats_to_rots, rot_to_quat, so3_exp
from vio_ros.core.options import ImuNoise, PipelineOptions
from vio_ros.core.sim.imu_synth import SynthOptions, synthesize_imu
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools.datasets import euroc_v102, kitti00


def _trajectory(t_s: np.ndarray, p: np.ndarray) -> Trajectory:
    """Build a trajectory of positions (N, 3) [m] at ``t_s`` (N,) [s], identity rotations."""
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t_s), 1))
    return Trajectory(np.round(t_s * 1e9).astype(np.int64), p, q)


def _drive(rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Return a drive (t, p): 3 m/s^2 for 4 s, then a 15 m-radius turn at 12 m/s (9.6 m/s^2)."""
    t = np.arange(0.0, 12.0, 1.0 / rate_hz)
    p = np.zeros((len(t), 3))
    a = t < 4.0
    p[a, 0] = 1.5 * t[a] ** 2
    tt = t[~a] - 4.0
    ang = 12.0 * tt / 15.0
    p[~a, 0] = 24.0 + 15.0 * np.sin(ang)
    p[~a, 1] = 15.0 * (1.0 - np.cos(ang))
    return t, p


def test_smooth_drive_with_a_hard_turn_has_no_jump() -> None:
    t, p = _drive(10.0)
    assert len(speed_jumps(_trajectory(t, p))) == 0


def test_position_noise_at_a_high_rate_is_not_a_jump() -> None:
    """Vicon-like 1 mm noise at 200 Hz: 40 m/s^2 from raw second differences, none at 0.1 s."""
    t, p = _drive(200.0)
    p = p + np.random.default_rng(3).normal(0.0, 0.001, p.shape)
    assert len(speed_jumps(_trajectory(t, p))) == 0
    fine = speed_jumps(_trajectory(t, p), SpeedJumpOptions(step_s=0.0))
    assert len(fine) > 100  # (why the truth is resampled)


def test_a_zig_zag_like_kitti00_at_309_s_is_found_where_it_is() -> None:
    """Steps of 0.72 m, then 0.78 / 0.50 / 0.63 / 0.52 m per 0.104 s, then 0.52 m."""
    steps = [0.72] * 20 + [0.78, 0.50, 0.63, 0.52] + [0.52] * 20
    t = np.arange(len(steps) + 1) * 0.104
    p = np.zeros((len(t), 3))
    p[1:, 0] = np.cumsum(steps)
    jumps = speed_jumps(_trajectory(t, p))
    found = np.round((jumps - round(t[0] * 1e9)) * 1e-9 / 0.104).astype(int)
    # accelerations +0.6, -26, +12, -10, 0 m/s^2 about poses 20..24: all but the first and last
    assert found.tolist() == [21, 22, 23]
    # a threshold above the largest passes them all
    assert len(speed_jumps(_trajectory(t, p), SpeedJumpOptions(max_accel=30.0))) == 0


def test_kitti00_truth_jumps_where_its_sweep_converges_slowly(data_dir: Path) -> None:
    """
    KITTI 00's truth jumps at 307-310 s; EuRoC V1_02's (a MAV, up to 6 m/s^2) never.

    The sweep metrics report them per case: the segment from 300 s has its first jump 7.2 s
    after the first VO pose, the one from 0 s at 36 s.
    """
    k = kitti00(data_dir)
    e = euroc_v102(data_dir)
    assert k.gt is not None and e.gt is not None
    t0 = k.gt.t_ns[0]
    at = (speed_jumps(k.gt) - t0) * 1e-9
    assert np.any((at > 307.0) & (at < 310.0))
    assert not np.any(at < 35.0)
    assert len(speed_jumps(e.gt)) == 0
    results = [run_case(SweepCase(1.0, None), segment(k, start, 150.0), PipelineOptions())
               for start in (0.0, 300.0)]
    first = [r.metrics["truth_first_speed_jump_s"] for r in results]
    assert first[0] is not None and 35.0 < first[0] < 37.0
    assert first[1] is not None and 6.0 < first[1] < 9.0
    s = summarize(results)
    assert s["cases_truth_jump_first_30s"] == 1
    assert s["max_t_within_5pct_without_truth_jump"] == results[0].metrics["t_within_5pct"]


def test_gyro_disagreement_is_the_noise_for_a_synthesised_imu_and_grows_with_a_wobble() -> None:
    """
    Agree to a synthesised gyro's noise; not with a truth that wobbles.

    A gyro synthesised from the truth agrees with it to its noise; a truth whose orientation
    wobbles (2 mrad at 3 Hz, as a smoothed or misaligned truth would) does not.
    """
    t = np.arange(0.0, 30.0, 0.01)
    yaw = 0.3 * np.sin(0.2 * t)
    q = np.array([rot_to_quat(so3_exp(np.array([0.0, 0.0, a]))) for a in yaw])
    body = Trajectory(np.round(t * 1e9).astype(np.int64),
                      np.column_stack([10.0 * t, np.zeros_like(t), np.zeros_like(t)]), q)
    noise = ImuNoise(gyro_noise_density=1.7e-4, rate_hz=200.0)
    opts = SynthOptions(rate_hz=200.0, seed=1, initial_gyro_bias=0.01)
    imu, truth = synthesize_imu(body, noise, opts)
    clean = gyro_disagreement(imu, truth)
    # white noise over 0.25 s: 1.7e-4 * sqrt(0.25) = 0.085 mrad per axis
    assert clean["gyro_vs_truth_windows"] == 119
    assert 0.05 < clean["gyro_vs_truth_mrad_median"] < 0.2  # type: ignore[operator]
    roll = 0.002 * np.sin(2 * np.pi * 3.0 * (truth.t_ns - truth.t_ns[0]) * 1e-9)
    wobble = np.array([rot_to_quat(so3_exp(np.array([r, 0.0, 0.0]))) for r in roll])
    shaken = Trajectory(truth.t_ns, truth.p,
                        np.array([quat_multiply(a, b) for a, b in zip(truth.q, wobble)]))
    bad = gyro_disagreement(imu, shaken)
    assert bad["gyro_vs_truth_mrad_median"] > 5 * clean["gyro_vs_truth_mrad_median"]  # type: ignore
    assert quats_to_rots(shaken.q).shape == (len(truth), 3, 3)
    # too short for two windows
    short = Trajectory(truth.t_ns[:40], truth.p[:40], truth.q[:40])
    assert gyro_disagreement(imu, short)["gyro_vs_truth_mrad_median"] is None


def _turning(t: np.ndarray, rate: np.ndarray) -> Trajectory:
    """Return a car at 10 m/s along x turning about z at ``rate`` (N,) [rad/s]."""
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    q = np.array([rot_to_quat(so3_exp(np.array([0.0, 0.0, a]))) for a in yaw])
    return Trajectory(np.round(t * 1e9).astype(np.int64),
                      np.column_stack([10.0 * t, np.zeros_like(t), np.zeros_like(t)]), q)


def test_a_gap_bridged_at_one_rate_is_found_and_a_driven_rate_is_not() -> None:
    """
    A 1.6 s gap bridged at one rate (KITTI 00 at 202.6 s) is found where it is.

    A recorded truth's rate wanders (here by 0.01 rad/s per 0.1 s, an INS's noise and a
    driver's steering), so a hold of 0.5 s is not taken for a gap; the windows free of the gap
    keep 1 s from it.
    """
    t = np.arange(0.0, 100.0, 0.1)
    rate = 0.2 + np.cumsum(np.random.default_rng(4).normal(0.0, 0.01, len(t)))
    assert held_rates(_turning(t, rate)) == []
    held = rate.copy()
    gap = (t >= 40.0) & (t <= 41.6)
    held[gap] = held[np.argmax(gap)]
    both = held.copy()
    both[700:706] = rate[700]  # 0.5 s
    found = held_rates(_turning(t, both))
    assert len(found) == 1
    a, b = (np.array(found[0]) - round(t[0] * 1e9)) * 1e-9
    assert 39.8 < a < 40.1 and 41.5 < b < 41.8
    # a shorter min_s finds chance holds of the driven rate too: 1 s is what tells a gap
    assert len(held_rates(_turning(t, rate), HeldRateOptions(min_s=0.3))) > 10
    starts = clean_windows(_turning(t, both), 30.0)
    assert len(starts) == 2 and starts[0] == 0.0 and 42.5 < starts[1] < 43.0
    assert clean_windows(_turning(t, both), 50.0) == [starts[1]]  # 0-39 s is too short


def test_kitti00_truth_holds_its_rate_in_nine_gaps_and_has_two_clean_windows(
        data_dir: Path) -> None:
    """
    KITTI 00's truth holds its angular rate over 9 stretches of 1.5-1.8 s (EuRoC's Vicon never).

    Among them the turns at 202.6 s (0.45 rad/s) and 278.4 s (0.63 rad/s); with the speed
    jumps they leave two 120 s windows (from 38.4 s and 323.4 s), which ``kitti_clean`` sweeps.
    """
    from bench.run_sweeps import CLEAN_WINDOW_S, clean_inputs  # (bench: its own package)

    k = kitti00(data_dir)
    e = euroc_v102(data_dir)
    assert k.gt is not None and e.gt is not None
    t0 = k.gt.t_ns[0]
    held = [((a - t0) * 1e-9, (b - t0) * 1e-9) for a, b in held_rates(k.gt)]
    assert len(held) == 9
    assert all(1.0 <= b - a <= 2.0 for a, b in held)
    assert any(202.0 < a < 203.5 for a, _ in held) and any(278.0 < a < 279.5 for a, _ in held)
    assert held_rates(e.gt) == []
    starts = clean_windows(k.gt, CLEAN_WINDOW_S)
    assert len(starts) == 2 and 38.0 < starts[0] < 39.0 and 323.0 < starts[1] < 324.0
    segs = clean_inputs(k, seeds=(0,))
    assert [len(held_rates(s.gt)) for _, s in segs if s.gt is not None] == [0, 0]
    r = run_case(SweepCase(1.0, None), segment(k, 195.0, 30.0), PipelineOptions())
    assert r.metrics["truth_held_rates"] == 3  # from 198.2, 202.6 and 219.1 s
