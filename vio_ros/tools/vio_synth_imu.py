"""
vio_synth_imu: synthesise an IMU (EuRoC CSV) from a ground-truth trajectory (KITTI or TUM).

Writes to OUT: imu0.csv, groundtruth.tum (body pose T_WI at the IMU rate), camera.yaml (T_BS of
the camera whose poses were given, in the body), imu.yaml (the noise used).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vio_ros.core.evaluation.truth import (
    HeldRateOptions,
    SpeedJumpOptions,
    clean_windows,
    held_rates,
    speed_jumps,
)
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import (
    MAX_LEVER_ARM_M,
    CameraConfig,
    read_imu_yaml,
    read_trajectory,
    write_camera_yaml,
    write_euroc_imu,
    write_imu_yaml,
    write_tum,
)
from vio_ros.core.sim.imu_synth import SynthOptions, kitti_to_body, synthesize_imu
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools.args import finite_float, seed_int
from vio_ros.tools.common import cli

MAX_RATE_HZ = 10_000.0  # a faster IMU is not one: --rate beyond is a typo (1e9 asked 154 GiB)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_synth_imu", description=__doc__)
    p.add_argument("trajectory", help="KITTI poses (camera 0) or TUM body poses")
    p.add_argument("--format", choices=["kitti", "tum"], default="kitti")
    p.add_argument("--times", help="KITTI times file")
    p.add_argument("--imu-config", required=True, help="Kalibr imu.yaml with the noise to add")
    p.add_argument("--rate", type=finite_float, default=100.0, help="IMU rate [Hz] (default 100)")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--lever", default="0,0,0",
                   help="KITTI: camera position in the body, x,y,z [m] (default 0,0,0)")
    p.add_argument("--initial-accel-bias", type=finite_float, default=0.05,
                   help="std of the initial accelerometer bias [m/s^2]")
    p.add_argument("--initial-gyro-bias", type=finite_float, default=0.002,
                   help="std of the initial gyro bias [rad/s]")
    p.add_argument("--noise-free", action="store_true", help="exact IMU: no noise, no bias")
    p.add_argument("--out", required=True)
    return p


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if not 0 < args.rate <= MAX_RATE_HZ:
        raise DataError("--rate", f"{args.rate} must be > 0 and at most {MAX_RATE_HZ:g} Hz")
    try:
        lever = np.array([float(v) for v in args.lever.split(",")])
    except ValueError:
        raise DataError("--lever", f"{args.lever!r} is not x,y,z") from None
    if lever.shape != (3,) or not np.all(np.isfinite(lever)):
        raise DataError("--lever", f"{args.lever!r} is not x,y,z (finite, in metres)")
    if float(np.max(np.abs(lever))) > MAX_LEVER_ARM_M:
        raise DataError("--lever", f"{args.lever!r} is not a camera-IMU lever arm (at most "
                                   f"{MAX_LEVER_ARM_M:g} m)")
    for flag, value in (("--initial-accel-bias", args.initial_accel_bias),
                        ("--initial-gyro-bias", args.initial_gyro_bias)):
        if value < 0.0:  # (finite_float refused nan and inf)
            raise DataError(flag, f"{value} is not a standard deviation (finite, >= 0)")
    traj = read_trajectory(args.trajectory, args.format, args.times)
    if len(traj) < 4:
        raise DataError(args.trajectory, f"{len(traj)} poses: at least 4 are needed to "
                                         "synthesise an IMU")
    noise = read_imu_yaml(args.imu_config)
    noise.rate_hz = args.rate
    if args.format == "kitti":
        body, T_BS = kitti_to_body(traj, lever)
    else:
        body, T_BS = traj, np.eye(4)
    imu, truth = synthesize_imu(body, noise, SynthOptions(
        rate_hz=args.rate, seed=args.seed, initial_accel_bias=args.initial_accel_bias,
        initial_gyro_bias=args.initial_gyro_bias, noise_free=args.noise_free))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_euroc_imu(out / "imu0.csv", imu)
    write_tum(out / "groundtruth.tum", truth)
    write_camera_yaml(out / "camera.yaml", CameraConfig(T_BS=T_BS), "camera in body")
    write_imu_yaml(out / "imu.yaml", noise, "noise used by vio_synth_imu")
    print(f"vio_synth_imu: {len(imu)} samples at {args.rate:g} Hz over "
          f"{(imu.t_ns[-1] - imu.t_ns[0]) * 1e-9:.1f} s -> {out}")
    flaws = truth_flaws(body)
    if flaws:
        print(f"vio_synth_imu: warning: {args.trajectory}: {flaws}", file=sys.stderr)
    return 0


WARN_WINDOW_S = 60.0  # the length of the flawless windows the warning lists [s]


def truth_flaws(body: Trajectory) -> str:
    """
    Describe what of ``body``'s motion no vehicle does, which the synthesised IMU inherits.

    Speed jumps and held angular rates (:mod:`vio_ros.core.evaluation.truth`), with the first
    of each [s after the first pose] and the windows of 60 s free of both; "" when none.
    """
    t0 = int(body.t_ns[0])
    held, jumps = held_rates(body), speed_jumps(body)
    parts = []
    if len(jumps):
        parts.append(f"its speed jumps {len(jumps)} times (faster than "
                     f"{SpeedJumpOptions().max_accel:g} m/s^2; first at "
                     f"{(int(jumps[0]) - t0) * 1e-9:.1f} s)")
    if held:
        parts.append(f"it holds its angular rate over {len(held)} stretches of at least "
                     f"{HeldRateOptions().min_s:g} s (first at {(held[0][0] - t0) * 1e-9:.1f} s; "
                     "in a recorded truth a gap bridged at one rate, in a noise-free "
                     "simulated one by construction)")
    if not parts:
        return ""
    windows = ", ".join(f"{w:.1f}" for w in clean_windows(body, WARN_WINDOW_S, held=held,
                                                          jumps=jumps))
    return ("; ".join(parts) + ": the IMU follows them, the camera does not; "
            f"{WARN_WINDOW_S:g} s windows free of them start at: {windows or 'none'} s")


if __name__ == "__main__":
    raise SystemExit(main())
