"""
vio_simulate: render an image sequence along a trajectory and write a EuRoC/ASL folder.

Trajectories: the built-in drive (default), KITTI poses (+ times), TUM or EuRoC ground truth
(body poses). The IMU is synthesised along it (noise from ``--imu-config``), or a real IMU file
(``--imu``, EuRoC CSV on the trajectory's clock) is copied for the rendered span. The world is a
street (road and facades) built around the path, or a room (``--world room``, walls/floor/ceiling
around a flight). The camera is the Málaga left camera looking forward from the body by default
(800x600, 20 Hz), or any camera yaml (``--camera-config``: ``T_BS``, intrinsics, radial-tangential
distortion, resolution; e.g. EuRoC's cam0). Textures are photographs when VIO_DATA_DIR holds the
EuRoC V1_01 frames (``--texture auto``), else procedural.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vio_ros.core.geometry import quats_to_rots
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import (
    CameraConfig,
    ImuData,
    read_camera_yaml,
    read_euroc_imu,
    read_imu_yaml,
    read_trajectory,
)
from vio_ros.core.options import ImuNoise
from vio_ros.core.sim.euroc_writer import write_euroc_folder
from vio_ros.core.sim.imu_synth import (
    SynthOptions,
    builtin_drive,
    forward_camera_T_BS,
    kitti_to_body,
    rotation_dance,
    shuttle_drive,
    shuttle_road,
    synthesize_imu,
)
from vio_ros.core.sim.renderer import (
    MALAGA_K,
    EffectsPipeline,
    Image,
    ImageEffects,
    PinholeCamera,
    distortion_maps,
    photo_textures,
    render,
)
from vio_ros.core.sim.world import StreetOptions, planes_near, room_world, street_world
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools.args import finite_float, seed_int
from vio_ros.tools.common import cli
from vio_ros.tools.datasets import data_dir


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_simulate", description=__doc__)
    p.add_argument("--trajectory", help="KITTI/TUM/EuRoC trajectory (default: built-in drive)")
    p.add_argument("--format", choices=["kitti", "tum", "euroc"], default="kitti")
    p.add_argument("--times", help="KITTI times file")
    p.add_argument("--start", type=finite_float, default=0.0,
                   help="skip this much of the trajectory [s]")
    p.add_argument("--duration", type=finite_float, default=60.0,
                   help="seconds (built-in drive, or a cap for a given trajectory)")
    p.add_argument("--motion", choices=["drive", "dance", "shuttle"], default="drive",
                   help="built-in trajectory: a car-like drive, a calibration dance (turns "
                        "about all axes, little travel), or a haul truck's shuttle (60 s laps: "
                        "out, stop, back in reverse, stop)")
    p.add_argument("--speed", type=finite_float, default=7.0,
                   help="built-in drive: mean speed; shuttle: top speed [m/s]")
    p.add_argument("--standstill", type=finite_float, default=2.0,
                   help="built-in drive: seconds at rest before it drives; shuttle: at each "
                        "stop [s]")
    p.add_argument("--street-width", type=finite_float, default=16.0,
                   help="street world: facade to facade [m]")
    p.add_argument("--camera", choices=["malaga", "vga"], default="malaga",
                   help="camera without --camera-config: the Málaga left camera (800x600, "
                        "f 621 px) or a 640x480 camera with f 500 px, looking forward")
    p.add_argument("--rate", type=finite_float, default=20.0, help="camera rate [Hz]")
    p.add_argument("--time-offset", type=finite_float, default=0.0,
                   help="camera clock behind the IMU's by this much: image stamps are "
                        "t_imu - offset (t_imu = t_cam + offset, as vio_calibrate reports it); "
                        "not written into the camera yaml [s]")
    p.add_argument("--imu-rate", type=finite_float, default=200.0, help="synthesised IMU rate [Hz]")
    p.add_argument("--imu-config", help="Kalibr imu.yaml for the IMU noise (default MEMS)")
    p.add_argument("--imu", help="real IMU (EuRoC CSV, same clock as the trajectory) instead of "
                                 "a synthesised one")
    p.add_argument("--camera-config", help="camera yaml (T_BS, intrinsics, distortion, "
                                           "resolution); default: Málaga left camera, forward")
    p.add_argument("--world", choices=["street", "room"], default="street")
    p.add_argument("--texture", choices=["auto", "photo", "procedural"], default="auto",
                   help="photo: EuRoC V1_01 frames from VIO_DATA_DIR (auto: if present)")
    p.add_argument("--noise", type=finite_float, default=0.0, help="image noise std [grey levels]")
    p.add_argument("--blur", type=finite_float, default=0.0, help="Gaussian blur std [px]")
    p.add_argument("--brightness", type=finite_float, default=0.0,
                   help="per-frame gain random-walk std (auto-exposure changes) [-]")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--out", required=True)
    return p


def load_photos(mode: str) -> list[Image]:
    """Load texture photographs (EuRoC V1_01 frames); [] means procedural textures."""
    if mode == "procedural":
        return []
    folder = data_dir() / "euroc_v101" / "cam0" / "data"
    files = sorted(folder.glob("*.png")) if folder.is_dir() else []
    if not files:
        if mode == "photo":
            raise DataError(folder, "no EuRoC frames for --texture photo (set VIO_DATA_DIR)")
        return []
    photos = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files[::47][:2]]
    return photo_textures([np.asarray(ph, dtype=np.uint8) for ph in photos if ph is not None])


def default_camera(rate: float, kind: str = "malaga") -> CameraConfig:
    """
    Return a forward camera at the body origin: the Málaga left camera (800x600) or ``"vga"``.

    ``"vga"``: 640x480, f = 500 px, principal point at the centre.
    """
    if kind == "vga":
        return CameraConfig(T_BS=forward_camera_T_BS(), intrinsics=np.array(
            [500.0, 500.0, 319.5, 239.5]), resolution=(640, 480), rate_hz=rate)
    return CameraConfig(T_BS=forward_camera_T_BS(), intrinsics=np.array(
        [MALAGA_K[0, 0], MALAGA_K[1, 1], MALAGA_K[0, 2], MALAGA_K[1, 2]]),
        resolution=(800, 600), rate_hz=rate)


SHUTTLE_LAP_S = 60.0  # --motion shuttle: one lap (out, stop, back, stop) [s]


def shuttle_distance(args: argparse.Namespace) -> float:
    """Return the shuttle's one-way distance [m]: its top speed (2 D / leg) is --speed."""
    return float(args.speed) * (0.5 * SHUTTLE_LAP_S - args.standstill) / 2.0


def body_trajectory(args: argparse.Namespace) -> Trajectory:
    """Return the body poses T_WI to render along (z up), cut to --start/--duration."""
    if args.trajectory is None:
        if args.motion == "dance":
            return rotation_dance(args.duration, 100.0, args.seed, args.standstill)
        if args.motion == "shuttle":
            return shuttle_drive(args.duration, 100.0, SHUTTLE_LAP_S, shuttle_distance(args),
                                 args.standstill)
        return builtin_drive(args.duration, 100.0, args.seed, args.standstill, args.speed)
    traj = read_trajectory(args.trajectory, args.format, args.times)
    body = kitti_to_body(traj, np.zeros(3))[0] if args.format == "kitti" else traj
    t0 = int(body.t_ns[0]) + int(args.start * 1e9)
    keep = (body.t_ns >= t0) & (body.t_ns <= t0 + int(args.duration * 1e9))
    if keep.sum() < 4:
        raise DataError(args.trajectory, "fewer than 4 poses in --start/--duration")
    return Trajectory(body.t_ns[keep], body.p[keep], body.q[keep])


def frame_renderer(truth: Trajectory, config: CameraConfig, world: str, photos: list[Image],
                   effects: ImageEffects | None = None,
                   street: StreetOptions | None = None,
                   world_path: Trajectory | None = None) -> Callable[[int], Image]:
    """
    Return ``render(t_ns) -> image`` for the camera ``config`` moving with the body ``truth``.

    The world (street or room) is built around ``world_path`` (default the body's own path: give
    one that runs each stretch of road once when the body drives it back and forth); a distorted
    camera is rendered wider as a pinhole and then distorted into its real image size.
    """
    fx, fy, cx, cy = config.intrinsics
    width, height = config.resolution
    distorted = bool(np.any(config.distortion != 0))
    margin = 0  # a distorted camera: render wider, then distort into the real image size
    maps = None
    if distorted:
        K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        mx, my = distortion_maps(K0, config.distortion, width, height,
                                 config.distortion_model)
        # wide enough for every ideal pixel the distorted image sees (a fisheye's corners reach
        # far out), capped: a ray beyond ~80 deg from the axis has no pinhole pixel
        reach = max(-mx.min(), mx.max() - width, -my.min(), my.max() - height, 0.0)
        margin = int(min(np.ceil(reach) + 4, 3 * max(width, height)))
        maps = (mx + margin, my + margin)
    K = np.array([[fx, 0, cx + margin], [0, fy, cy + margin], [0, 0, 1.0]])
    cam = PinholeCamera(K=K, width=width + 2 * margin, height=height + 2 * margin,
                        near_m=0.1 if world == "room" else 0.3)
    path = truth if world_path is None else world_path
    planes = room_world(path, photos=photos) if world == "room" \
        else street_world(path, street, photos=photos)
    post = EffectsPipeline(effects or ImageEffects())
    T_BS = config.T_BS

    def render_frame(t_ns: int) -> Image:
        b = truth.interpolate(np.array([t_ns], dtype=np.int64))
        R_WB = quats_to_rots(b.q)[0]
        p_WC = b.p[0] + R_WB @ T_BS[:3, 3]
        near = planes if world == "room" else planes_near(planes, p_WC, 80.0)
        img = render(near, R_WB @ T_BS[:3, :3], p_WC, cam)
        if maps is not None:
            img = np.asarray(cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR), dtype=np.uint8)
        return post(img)

    return render_frame


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if not (args.rate > 0 and args.imu_rate > 0 and args.duration > 0 and args.start >= 0):
        raise DataError("--rate/--imu-rate/--duration/--start", "must be > 0 (start >= 0)")
    if not (args.speed > 0 and args.standstill >= 0 and args.street_width > 2.0):
        raise DataError("--speed/--standstill/--street-width",
                        "speed must be > 0, standstill >= 0, street width > 2 m")
    if args.motion == "shuttle" and not args.standstill < 0.5 * SHUTTLE_LAP_S - 1.0:
        raise DataError("--standstill", f"{args.standstill} s: a shuttle stop must be shorter "
                                        f"than {0.5 * SHUTTLE_LAP_S - 1.0:.0f} s")
    if abs(args.time_offset) > 1.0:
        raise DataError("--time-offset", "must be within +-1 s")
    if min(args.noise, args.blur, args.brightness) < 0:
        raise DataError("--noise/--blur/--brightness", "must be >= 0")
    noise = read_imu_yaml(args.imu_config) if args.imu_config else ImuNoise()
    body = body_trajectory(args)
    imu: ImuData
    if args.imu:
        real = read_euroc_imu(args.imu)
        m = (real.t_ns >= body.t_ns[0]) & (real.t_ns <= body.t_ns[-1])
        if m.sum() < 10:
            raise DataError(args.imu, "does not overlap the trajectory in time")
        imu, truth = ImuData(real.t_ns[m], real.w[m], real.a[m]), body
    else:
        noise.rate_hz = args.imu_rate
        imu, truth = synthesize_imu(body, noise, SynthOptions(
            rate_hz=args.imu_rate, seed=args.seed, initial_accel_bias=0.05,
            initial_gyro_bias=0.002))
    config = read_camera_yaml(args.camera_config) if args.camera_config \
        else default_camera(args.rate, args.camera)
    config.rate_hz = args.rate
    photos = load_photos(args.texture)
    road = shuttle_road(SHUTTLE_LAP_S, shuttle_distance(args), args.standstill) \
        if args.motion == "shuttle" and args.trajectory is None else None
    render_frame = frame_renderer(truth, config, args.world, photos,
                                  ImageEffects(args.noise, args.blur, args.brightness, args.seed),
                                  StreetOptions(half_width_m=0.5 * args.street_width),
                                  world_path=road)
    off_ns = round(args.time_offset * 1e9)
    first = max(int(truth.t_ns[0]), int(imu.t_ns[0])) + 100_000_000 + abs(off_ns)
    last = min(int(truth.t_ns[-1]), int(imu.t_ns[-1])) - 100_000_000 - abs(off_ns)
    frames = np.arange(first, last, int(1e9 / args.rate))
    if len(frames) < 2:
        raise DataError("--duration", "shorter than two camera frames")

    with tqdm(total=len(frames), desc="vio_simulate", unit="frame", mininterval=1.0) as bar:
        mav = write_euroc_folder(Path(args.out), imu=imu, noise=noise, truth=truth,
                                 camera=config, frames=frames - off_ns,
                                 render_frame=lambda t_cam: render_frame(t_cam + off_ns),
                                 progress=bar.update)
    texture = "photo" if photos else "procedural"
    print(f"vio_simulate: {len(frames)} frames ({texture} texture, {args.world}), "
          f"{len(imu)} IMU samples ({'real' if args.imu else 'synthesised'}) -> {mav}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
