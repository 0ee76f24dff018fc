"""
Checks of a ground truth's physical plausibility.

A benchmark whose IMU is synthesised from its ground truth (KITTI has none) inherits every
glitch of that truth: a GNSS/INS truth that holds its speed while the car brakes, then zig-zags
back (KITTI 00 at 307-310 s: steps of 0.78, 0.50, 0.63, 0.52 m per 0.104 s), gives the
synthesised IMU decelerations of up to 26 m/s^2 that the camera never saw. A filter then has
to explain an IMU and a VO that disagree; its scale error over such a stretch is the data's.
:func:`speed_jumps` finds such places, so a sweep can say which of its cases hold one.
A truth can also hold its angular rate: KITTI 00's holds it constant (to 3e-3 rad/s) over nine
stretches of 1.5-1.8 s, in turns of up to 0.63 rad/s, the mark of a gap in its INS record
filled by interpolation; the camera's rotation there varies (S-PTAM's orientation leaves the
truth's by up to 0.1 rad and comes back). :func:`held_rates` finds them, and
:func:`clean_windows` the stretches of a truth free of both flaws.

The other way round, a recording rendered along a ground truth with a real IMU (the V1_01
render) has images that follow the truth and a gyro that follows the real motion:
:func:`gyro_disagreement` measures how far the two rotations part over a keyframe's span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import quats_to_rots, so3_log_batch
from vio_ros.core.io.formats import ImuData
from vio_ros.core.trajectory import Trajectory


@dataclass
class SpeedJumpOptions:
    """Where a truth's speed changes faster than a vehicle can."""

    step_s: float = 0.1  # the truth is resampled at poses at least this far apart: finer
    # steps turn its position noise into acceleration (1 mm / (5 ms)^2 = 40 m/s^2) [s]
    max_accel: float = 8.0  # a change of speed faster than this is a glitch: a car's hardest
    # braking on dry asphalt is about 8 m/s^2 (a flying MAV in EuRoC V1_02 reaches 6) [m/s^2]


def _resampled(truth: Trajectory, step_s: float) -> NDArray[np.int64]:
    """Return the indices of ``truth``'s poses at least ``step_s`` [s] apart, from the first."""
    t = np.asarray(truth.t_ns, dtype=np.int64)
    step_ns = round(step_s * 1e9)
    keep = [0]
    for i in range(1, len(t)):
        if t[i] - t[keep[-1]] >= step_ns:
            keep.append(i)
    return np.array(keep, dtype=np.int64)


def speed_jumps(truth: Trajectory, options: SpeedJumpOptions | None = None) -> NDArray[np.int64]:
    """
    Return the stamps [ns] where ``truth``'s speed changes faster than ``max_accel``.

    Positions (N, 3) [m] at poses at least ``step_s`` apart; speed from consecutive ones, its
    rate of change from consecutive speeds, each placed at the middle pose of its three. Only
    the speed (not the velocity's direction, which turns legitimately) is tested. Empty for
    fewer than 3 poses.
    """
    o = options or SpeedJumpOptions()
    if len(truth.t_ns) < 3:
        return np.zeros(0, np.int64)
    k = _resampled(truth, o.step_s)
    if len(k) < 3:
        return np.zeros(0, np.int64)
    tk = np.asarray(truth.t_ns, dtype=np.int64)[k]
    dt = np.diff(tk) * 1e-9
    speed = np.linalg.norm(np.diff(truth.p[k], axis=0), axis=1) / dt
    accel = np.diff(speed) / (0.5 * (dt[1:] + dt[:-1]))
    return np.asarray(tk[1:-1][np.abs(accel) > o.max_accel], dtype=np.int64)


@dataclass
class HeldRateOptions:
    """Where a truth's angular rate stays constant for longer than a moving vehicle's does."""

    step_s: float = 0.1  # the truth is resampled at poses at least this far apart (as in
    # SpeedJumpOptions: at 200 Hz a real rate changes little between samples) [s]
    rate_tol: float = 3e-3  # consecutive rates within this of each other are "the same"; a
    # driven car's rate changes by more every 0.1 s (KITTI 00: 9 stretches held, 1.5-1.8 s
    # each, out of 470 s) [rad/s]
    min_s: float = 1.0  # a stretch held at least this long is a gap in the record [s]


def held_rates(truth: Trajectory, options: HeldRateOptions | None = None,
               ) -> list[tuple[int, int]]:
    """
    Return the stretches ``(first, last)`` stamps [ns] where ``truth`` holds its angular rate.

    The body rate (3,) [rad/s] between consecutive resampled poses (``step_s`` apart); a
    stretch is a run of rates each within ``rate_tol`` of the one before, from the first pose
    of its first rate to the last pose of its last, at least ``min_s`` long. Empty for fewer
    than 3 poses. A recorded truth's rate keeps changing, so a held one is a gap bridged at
    one rate; a noise-free simulated truth holds its rate by construction on every straight
    and steady turn, so there the stretches mean nothing.
    """
    o = options or HeldRateOptions()
    k = _resampled(truth, o.step_s)
    if len(k) < 3:
        return []
    tk = truth.t_ns[k]
    R = quats_to_rots(truth.q[k])
    dt = np.diff(tk) * 1e-9
    w = so3_log_batch(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / dt[:, None]  # (M-1, 3) body rate
    same = np.linalg.norm(np.diff(w, axis=0), axis=1) <= o.rate_tol  # rate i+1 vs rate i
    out: list[tuple[int, int]] = []
    i = 0
    while i < len(same):
        if not same[i]:
            i += 1
            continue
        j = i
        while j < len(same) and same[j]:
            j += 1
        first, last = int(tk[i]), int(tk[j + 1])  # rates i..j span poses i..j+1
        if (last - first) * 1e-9 >= o.min_s:
            out.append((first, last))
        i = j
    return out


def clean_windows(truth: Trajectory, duration_s: float, margin_s: float = 1.0,
                  held: list[tuple[int, int]] | None = None,
                  jumps: NDArray[np.int64] | None = None) -> list[float]:
    """
    Return start times [s after the truth's first stamp] of windows free of the truth's flaws.

    A window lasts ``duration_s`` [s] and keeps ``margin_s`` [s] from every held-rate stretch
    (``held``, default :func:`held_rates`) and every speed jump (``jumps`` [ns], default
    :func:`speed_jumps`); one window per flawless stretch long enough, starting ``margin_s``
    after the flaw before it (or at the start).
    """
    t0, t1 = int(truth.t_ns[0]), int(truth.t_ns[-1])
    held = held_rates(truth) if held is None else held
    jumps = speed_jumps(truth) if jumps is None else jumps
    flaws = sorted(held + [(int(j), int(j)) for j in jumps])
    margin = round(margin_s * 1e9)
    need = round(duration_s * 1e9)
    out: list[float] = []
    start = t0
    for a, b in [*flaws, (t1 + margin, t1 + margin)]:
        if a - margin - start >= need:
            out.append((start - t0) * 1e-9)
        start = max(start, b + margin)
    return out


def gyro_disagreement(imu: ImuData, truth: Trajectory, window_s: float = 0.25,
                      bias_window_s: float = 10.0) -> dict[str, float | int | None]:
    """
    Compare the gyro's rotation with the truth's over windows of ``window_s`` [s].

    ``truth``: the IMU (body) orientation in the world, on the IMU's clock. The gyro's rate,
    its bias (the median difference to the truth's rate over ``bias_window_s`` around each
    window) taken out, is integrated over each window and set against the truth's rotation there
    (to first order: the rate errors summed in the window's first body frame). Returns the
    median and 90th percentile of the difference [mrad] (``gyro_vs_truth_mrad_median`` /
    ``_p90``) and the number of windows; None where fewer than two windows fit. A gyro
    synthesised from the truth gives its noise; a real gyro against a smoothed truth more.
    """
    none: dict[str, float | int | None] = {"gyro_vs_truth_mrad_median": None,
                                           "gyro_vs_truth_mrad_p90": None,
                                           "gyro_vs_truth_windows": 0}
    t = imu.t_ns
    inside = (t >= truth.t_ns[0]) & (t <= truth.t_ns[-1])
    t, w = t[inside], imu.w[inside]
    if len(t) < 3:
        return none
    R = quats_to_rots(truth.interpolate(t).q)
    dt = np.diff(t) * 1e-9
    w_truth = so3_log_batch(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / dt[:, None]
    err = 0.5 * (w[:-1] + w[1:]) - w_truth  # (N-1, 3) body-rate error: bias plus noise
    step = max(round(window_s / float(np.median(dt))), 1)
    half = max(round(0.5 * bias_window_s / float(np.median(dt))), 1)
    out = []
    for k in range(0, len(err) - step + 1, step):
        b = np.median(err[max(0, k - half):k + step + half], axis=0)
        R0 = R[k].T @ R[k:k + step]  # (step, 3, 3): each sample's body frame in the first
        e = np.einsum("nij,nj->i", R0, (err[k:k + step] - b) * dt[k:k + step, None])
        out.append(float(np.linalg.norm(e)) * 1e3)
    if len(out) < 2:
        return none
    return {"gyro_vs_truth_mrad_median": float(np.median(out)),
            "gyro_vs_truth_mrad_p90": float(np.percentile(out, 90)),
            "gyro_vs_truth_windows": len(out)}
