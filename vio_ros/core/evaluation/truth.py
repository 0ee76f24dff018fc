"""
Checks of a ground truth's physical plausibility.

A benchmark whose IMU is synthesised from its ground truth (KITTI has none) inherits every
glitch of that truth: a GNSS/INS truth that holds its speed while the car brakes, then zig-zags
back (KITTI 00 at 307-310 s: steps of 0.78, 0.50, 0.63, 0.52 m per 0.104 s), gives the
synthesised IMU decelerations of up to 26 m/s^2 that the camera never saw. A filter then has
to explain an IMU and a VO that disagree; its scale error over such a stretch is the data's.
:func:`speed_jumps` finds such places, so a sweep can say which of its cases hold one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.trajectory import Trajectory


@dataclass
class SpeedJumpOptions:
    """Where a truth's speed changes faster than a vehicle can."""

    step_s: float = 0.1  # the truth is resampled at poses at least this far apart: finer
    # steps turn its position noise into acceleration (1 mm / (5 ms)^2 = 40 m/s^2) [s]
    max_accel: float = 8.0  # a change of speed faster than this is a glitch: a car's hardest
    # braking on dry asphalt is about 8 m/s^2 (a flying MAV in EuRoC V1_02 reaches 6) [m/s^2]


def speed_jumps(truth: Trajectory, options: SpeedJumpOptions | None = None) -> NDArray[np.int64]:
    """
    Return the stamps [ns] where ``truth``'s speed changes faster than ``max_accel``.

    Positions (N, 3) [m] at poses at least ``step_s`` apart; speed from consecutive ones, its
    rate of change from consecutive speeds, each placed at the middle pose of its three. Only
    the speed (not the velocity's direction, which turns legitimately) is tested. Empty for
    fewer than 3 poses.
    """
    o = options or SpeedJumpOptions()
    t = np.asarray(truth.t_ns, dtype=np.int64)
    if len(t) < 3:
        return np.zeros(0, np.int64)
    step_ns = round(o.step_s * 1e9)
    keep = [0]
    for i in range(1, len(t)):
        if t[i] - t[keep[-1]] >= step_ns:
            keep.append(i)
    k = np.array(keep)
    if len(k) < 3:
        return np.zeros(0, np.int64)
    tk = t[k]
    dt = np.diff(tk) * 1e-9
    speed = np.linalg.norm(np.diff(truth.p[k], axis=0), axis=1) / dt
    accel = np.diff(speed) / (0.5 * (dt[1:] + dt[:-1]))
    return np.asarray(tk[1:-1][np.abs(accel) > o.max_accel], dtype=np.int64)
