"""
vio_simulate: render an image sequence along a trajectory and write an EuRoC/ASL folder.

Trajectories: the built-in drive (default), KITTI poses (+ times), TUM or EuRoC ground truth
(body poses). The IMU is synthesised along it (noise from ``--imu-config``). The world is a street
(road and facades) built around the path; the camera looks forward from the body (``T_BS``) with
the Málaga left-camera intrinsics by default (800x600, 20 Hz).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vio_ros.core.geometry import quats_to_rots
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig, read_imu_yaml, read_trajectory
from vio_ros.core.options import ImuNoise
from vio_ros.core.sim.euroc_writer import write_euroc_folder
from vio_ros.core.sim.imu_synth import (
    SynthOptions,
    builtin_drive,
    forward_camera_T_BS,
    kitti_to_body,
    synthesize_imu,
)
from vio_ros.core.sim.renderer import MALAGA_K, PinholeCamera, render
from vio_ros.core.sim.world import planes_near, street_world
from vio_ros.tools.common import cli


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_simulate", description=__doc__)
    p.add_argument("--trajectory", help="KITTI/TUM/EuRoC trajectory (default: built-in drive)")
    p.add_argument("--format", choices=["kitti", "tum", "euroc"], default="kitti")
    p.add_argument("--times", help="KITTI times file")
    p.add_argument("--duration", type=float, default=60.0,
                   help="seconds (built-in drive, or a cap for a given trajectory)")
    p.add_argument("--rate", type=float, default=20.0, help="camera rate [Hz]")
    p.add_argument("--imu-rate", type=float, default=200.0, help="IMU rate [Hz]")
    p.add_argument("--imu-config", help="Kalibr imu.yaml for the IMU noise (default MEMS)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    return p


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if not (args.rate > 0 and args.imu_rate > 0 and args.duration > 0):
        raise DataError("--rate/--imu-rate/--duration", "must be > 0")
    noise = read_imu_yaml(args.imu_config) if args.imu_config else ImuNoise()
    noise.rate_hz = args.imu_rate
    if args.trajectory is None:
        body = builtin_drive(args.duration, 100.0, args.seed)
    else:
        traj = read_trajectory(args.trajectory, args.format, args.times)
        body = kitti_to_body(traj, np.zeros(3))[0] if args.format == "kitti" else traj
        keep = body.t_ns <= body.t_ns[0] + int(args.duration * 1e9)
        body = type(body)(body.t_ns[keep], body.p[keep], body.q[keep])
    imu, truth = synthesize_imu(body, noise, SynthOptions(
        rate_hz=args.imu_rate, seed=args.seed, initial_accel_bias=0.05,
        initial_gyro_bias=0.002))
    T_BS = forward_camera_T_BS()
    cam = PinholeCamera(K=MALAGA_K.copy())
    config = CameraConfig(T_BS=T_BS, intrinsics=np.array(
        [MALAGA_K[0, 0], MALAGA_K[1, 1], MALAGA_K[0, 2], MALAGA_K[1, 2]]),
        resolution=(cam.width, cam.height), rate_hz=args.rate)
    planes = street_world(truth)
    frames = np.arange(int(truth.t_ns[0]) + 100_000_000, int(truth.t_ns[-1]) - 100_000_000,
                       int(1e9 / args.rate))

    def render_frame(t_ns: int) -> np.ndarray:
        b = truth.interpolate(np.array([t_ns], dtype=np.int64))
        R_WB = quats_to_rots(b.q)[0]
        p_WC = b.p[0] + R_WB @ T_BS[:3, 3]
        return render(planes_near(planes, p_WC, 80.0), R_WB @ T_BS[:3, :3], p_WC, cam)

    with tqdm(total=len(frames), desc="vio_simulate", unit="frame") as bar:
        mav = write_euroc_folder(Path(args.out), imu=imu, noise=noise, truth=truth,
                                 camera=config, frames=frames, render_frame=render_frame,
                                 progress=bar.update)
    print(f"vio_simulate: {len(frames)} frames, {len(imu)} IMU samples -> {mav}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
