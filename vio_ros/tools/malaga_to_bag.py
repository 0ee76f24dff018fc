"""
malaga_to_bag: convert a Málaga urban dataset extract to a rosbag2 (rosbags, no ROS needed).

Topics: /imu/data (sensor_msgs/Imu, frame imu_link, covariances from the noise yaml),
/camera/image_raw (mono8; or /camera/image_raw/compressed, JPEG passthrough), /camera/camera_info,
optional /camera_right/..., /gps/fix (NavSatFix, degrees), /ground_truth/odometry (Local X/Y/Z).
The bag is written under a temporary name and renamed at the end: an interrupted run leaves
no half bag.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig, read_camera_yaml, read_imu_yaml
from vio_ros.core.io.malaga import (
    DEFAULT_GYRO_COLUMNS,
    MALAGA_BASELINE_M,
    MALAGA_INTRINSICS,
    MALAGA_RESOLUTION,
    find_extract,
    read_malaga_gps,
    read_malaga_imu,
    sanity_checks,
)
from vio_ros.core.options import ImuNoise
from vio_ros.tools.args import finite_float
from vio_ros.tools.common import cli

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
NAVSAT_STATUS = {0: -1, 1: 0, 2: 1, 4: 2, 5: 2, 6: 0}  # Málaga fix -> NavSatStatus.status


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="malaga_to_bag", description=__doc__)
    p.add_argument("extract", help="the extract folder (e.g. malaga-urban-dataset-extract-07)")
    p.add_argument("-o", "--output", required=True, help="the bag directory to create")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument("--start", type=finite_float, default=0.0, help="skip the first S seconds")
    p.add_argument("--duration", type=finite_float, default=0.0, help="convert D seconds (0: all)")
    p.add_argument("--stereo", action="store_true", help="also write the right camera")
    p.add_argument("--compressed", action="store_true", help="JPEG passthrough")
    p.add_argument("--gyro-axes", default=",".join(str(c) for c in DEFAULT_GYRO_COLUMNS),
                   help="IMU columns (Time = 0) of the rates about x,y,z (default 6,5,4); "
                        "a minus sign flips an axis, e.g. 6,5,-4")
    p.add_argument("--camera-config", help="camera yaml (intrinsics); default: Málaga left")
    p.add_argument("--imu-config", help="Kalibr imu.yaml for the covariances; default Xsens")
    p.add_argument("--force", action="store_true", help="write even if sanity checks fail")
    return p


def _header(t_ns: int, frame: str) -> Any:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                    frame_id=frame)


def _vec3(v: Any) -> Any:
    return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _camera_info(t_ns: int, frame: str, cam: CameraConfig, tx: float) -> Any:
    fx, fy, cx, cy = (float(v) for v in cam.intrinsics)
    w, h = cam.resolution
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    p = np.array([fx, 0, cx, tx, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(t_ns, frame), height=h, width=w, distortion_model="plumb_bob",
        d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=p, binning_x=0, binning_y=0, roi=roi)


def _write(writer: Writer, conn: Any, t_ns: int, msg: Any) -> None:
    writer.write(conn, int(t_ns), TS.serialize_cdr(msg, msg.__msgtype__))


def convert(args: argparse.Namespace) -> dict[str, int]:
    """Convert; returns the message count per topic."""
    ext = find_extract(args.extract)
    if args.start < 0.0:  # (finite_float refused nan and inf)
        raise DataError("--start", f"{args.start}: seconds from the extract's start, >= 0")
    if args.duration < 0.0:
        raise DataError("--duration", f"{args.duration}: seconds, >= 0 (0: to the end)")
    try:
        cols = tuple(int(c) for c in args.gyro_axes.split(","))
    except ValueError:
        raise DataError("--gyro-axes", f"{args.gyro_axes!r} is not three column numbers") from None
    if len(cols) != 3 or sorted(abs(c) for c in cols) != [4, 5, 6]:
        raise DataError("--gyro-axes", f"{args.gyro_axes!r}: the columns 4, 5, 6 in some order, "
                                       "each optionally negated")
    imu = read_malaga_imu(ext.imu_file, (cols[0], cols[1], cols[2]))
    gps = read_malaga_gps(ext.gps_file) if ext.gps_file else None
    problems = sanity_checks(ext, imu, gps)
    for p in problems:
        print(f"malaga_to_bag: check: {p}", file=sys.stderr)
    if problems and not args.force:
        raise DataError(ext.root, f"{len(problems)} sanity check(s) failed (see above); "
                                  "fix the options or pass --force")
    cam = read_camera_yaml(args.camera_config) if args.camera_config else CameraConfig(
        intrinsics=np.array(MALAGA_INTRINSICS), resolution=MALAGA_RESOLUTION, rate_hz=20.0)
    if cam.resolution == (0, 0):
        cam.resolution = MALAGA_RESOLUTION
    noise = read_imu_yaml(args.imu_config) if args.imu_config else ImuNoise(
        1.0e-3, 1.75e-4, 2.0e-4, 2.0e-5, 100.0)
    # integer ns: float64 cannot hold 1.26e18 ns exactly, and a first stamp rounded up lost
    # the first IMU sample and image of an extract
    t_start = int(imu.t_ns[0]) + round(args.start * 1e9)
    t_end = int(imu.t_ns[-1]) if args.duration <= 0 else t_start + round(args.duration * 1e9)
    if t_start > int(imu.t_ns[-1]):
        span = (int(imu.t_ns[-1]) - int(imu.t_ns[0])) * 1e-9
        raise DataError("--start", f"{args.start} s: past the extract's end ({span:.1f} s of IMU)")
    out = Path(args.output)
    if out.exists():
        raise DataError(out, "exists already (rosbag2 refuses to overwrite)")
    staging = out.with_name(f".{out.name}.partial")  # the bag is built in staging/<name>
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    tmp = staging / out.name
    plugin = StoragePlugin.MCAP if args.storage == "mcap" else StoragePlugin.SQLITE3
    counts: dict[str, int] = {}
    acc_var = (noise.accel_noise_density**2) * noise.rate_hz  # REP-145: per-sample variance
    gyr_var = (noise.gyro_noise_density**2) * noise.rate_hz
    try:
        with Writer(tmp, version=9, storage_plugin=plugin) as writer:
            def conn(topic: str, typ: str) -> Any:
                counts[topic] = 0
                return writer.add_connection(topic, typ, typestore=TS)

            c_imu = conn("/imu/data", "sensor_msgs/msg/Imu")
            img_topic = "/camera/image_raw/compressed" if args.compressed else "/camera/image_raw"
            img_type = "sensor_msgs/msg/CompressedImage" if args.compressed \
                else "sensor_msgs/msg/Image"
            sides = [("left", "/camera", ext.left, 0.0)]
            if args.stereo:
                sides.append(("right", "/camera_right", ext.right,
                              -float(cam.intrinsics[0]) * MALAGA_BASELINE_M))
            c_img = {s: conn(img_topic.replace("/camera", base), img_type)
                     for s, base, _, _ in sides}
            c_info = {s: conn(f"{base}/camera_info", "sensor_msgs/msg/CameraInfo")
                      for s, base, _, _ in sides}
            c_fix = conn("/gps/fix", "sensor_msgs/msg/NavSatFix") if gps else None
            c_gt = conn("/ground_truth/odometry", "nav_msgs/msg/Odometry") if gps else None
            for i in range(len(imu.t_ns)):
                t = int(imu.t_ns[i])
                if not t_start <= t <= t_end:
                    continue
                msg = T["sensor_msgs/msg/Imu"](
                    header=_header(t, "imu_link"),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=np.array([-1.0] + [0.0] * 8),  # not provided
                    angular_velocity=_vec3(imu.gyro[i]),
                    angular_velocity_covariance=np.diag([gyr_var] * 3).reshape(-1),
                    linear_acceleration=_vec3(imu.accel[i]),
                    linear_acceleration_covariance=np.diag([acc_var] * 3).reshape(-1))
                _write(writer, c_imu, t, msg)
                counts["/imu/data"] += 1
            for side, base, files, tx in sides:
                frame = f"{base.strip('/')}_optical_frame"
                sel = [(t, f) for t, f in files if t_start <= t <= t_end]
                for t, f in tqdm(sel, desc=f"malaga_to_bag {side}", unit="img",
                                 disable=not sys.stderr.isatty()):
                    if args.compressed:
                        msg = T["sensor_msgs/msg/CompressedImage"](
                            header=_header(t, frame), format="jpeg",
                            data=np.frombuffer(f.read_bytes(), dtype=np.uint8))
                    else:
                        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                        if img is None:
                            raise DataError(f, "not a readable JPEG image")
                        msg = T["sensor_msgs/msg/Image"](
                            header=_header(t, frame), height=img.shape[0], width=img.shape[1],
                            encoding="mono8", is_bigendian=0, step=img.shape[1],
                            data=np.ascontiguousarray(img).reshape(-1))
                    _write(writer, c_img[side], t, msg)
                    _write(writer, c_info[side], t, _camera_info(t, frame, cam, tx))
                    counts[c_img[side].topic] += 1
                    counts[c_info[side].topic] += 1
            if gps is not None and c_fix is not None and c_gt is not None:
                for i in range(len(gps.t_ns)):
                    t = int(gps.t_ns[i])
                    if not t_start <= t <= t_end:
                        continue
                    status = T["sensor_msgs/msg/NavSatStatus"](
                        status=NAVSAT_STATUS.get(int(gps.fix[i]), 0), service=1)
                    fix = T["sensor_msgs/msg/NavSatFix"](
                        header=_header(t, "gps_link"), status=status,
                        latitude=float(np.degrees(gps.lat[i])),
                        longitude=float(np.degrees(gps.lon[i])), altitude=float(gps.alt[i]),
                        position_covariance=np.zeros(9), position_covariance_type=0)
                    _write(writer, c_fix, t, fix)
                    odom = _odometry(t, gps.local[i])
                    _write(writer, c_gt, t, odom)
                    counts["/gps/fix"] += 1
                    counts["/ground_truth/odometry"] += 1
        if min(counts["/imu/data"], counts[c_img["left"].topic]) < 2:  # no bag to run on
            raise DataError("--start/--duration", f"the window [{args.start:g} s, "
                            f"{'end' if args.duration <= 0 else f'+{args.duration:g} s'}] holds "
                            f"{counts['/imu/data']} IMU samples and "
                            f"{counts[c_img['left'].topic]} images: need 2 of each")
        tmp.rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return counts


def _odometry(t_ns: int, p: Any) -> Any:
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    cov = np.diag([0.05, 0.05, 0.1, 1e6, 1e6, 1e6]).reshape(-1)  # position only
    twist = T["geometry_msgs/msg/Twist"](linear=_vec3([0, 0, 0]), angular=_vec3([0, 0, 0]))
    return T["nav_msgs/msg/Odometry"](
        header=_header(t_ns, "map"), child_frame_id="gps_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=twist, covariance=np.full(36, 0.0)))


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    counts = convert(args)
    print(f"malaga_to_bag: {args.output}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
