"""
Write simulated data in the Málaga extract layout (the converter's fixtures).

Files: ``<name>_rectified_800x600_Images/img_CAMERA1_<t>_{left,right}.jpg``, ``<name>_IMAGES.txt``,
``<name>_all-sensors_IMU.txt`` (16 columns) and ``<name>_all-sensors_GPS.txt`` (25 columns).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from vio_ros.core.io.formats import ImuData
from vio_ros.core.io.image_writer import ImageWriter
from vio_ros.core.trajectory import Trajectory

EARTH_RADIUS_M = 6_378_137.0
ORIGIN_LAT_LON = (np.radians(36.7213), np.radians(-4.4214))  # Málaga


def _stamp(t_ns: int) -> str:
    return f"{t_ns // 1_000_000_000}.{(t_ns % 1_000_000_000) // 1000:06d}"


def texture_image(t_ns: int, width: int = 800, height: int = 600) -> NDArray[np.uint8]:
    """Make a deterministic grey test image (smooth noise: JPEG and ORB see structure)."""
    rng = np.random.default_rng(t_ns % (2**32))
    small = rng.integers(0, 256, (height // 8, width // 8)).astype(np.uint8)
    return np.asarray(cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC),
                      dtype=np.uint8)


def write_malaga_extract(out: Path, name: str, body: Trajectory, imu: ImuData, *,
                         image_rate_hz: float = 20.0, gps_rate_hz: float = 1.0,
                         stereo: bool = True,
                         image_fn: Callable[[int], NDArray[np.uint8]] = texture_image) -> Path:
    """Write one extract folder ``out/<name>`` from body truth (T_WI, z up) and an IMU."""
    root = out / name
    images = root / f"{name}_rectified_800x600_Images"
    images.mkdir(parents=True, exist_ok=True)
    t0, t1 = int(imu.t_ns[0]), int(imu.t_ns[-1])
    names = []
    with ImageWriter() as writer:
        for t in np.arange(t0 + 50_000_000, t1 - 50_000_000, int(1e9 / image_rate_hz)):
            img = image_fn(int(t))
            for side in ("left", "right") if stereo else ("left",):
                fname = f"img_CAMERA1_{_stamp(int(t))}_{side}.jpg"
                writer.put(images / fname, img if side == "left" else np.roll(img, -8, 1))
                names.append(fname)
    (root / f"{name}_IMAGES.txt").write_text("\n".join(names) + "\n")
    truth = body.interpolate(imu.t_ns)
    ypr = Rotation.from_quat(np.column_stack([truth.q[:, 1:], truth.q[:, 0]])).as_euler("ZYX")
    vel = np.gradient(truth.p, imu.t_ns * 1e-9, axis=0)
    with (root / f"{name}_all-sensors_IMU.txt").open("w") as fh:
        fh.write("%  Time  IMU_X_ACC  IMU_Y_ACC  IMU_Z_ACC  IMU_YAW_VEL  IMU_PITCH_VEL  "
                 "IMU_ROLL_VEL  IMU_X_VEL  IMU_Y_VEL  IMU_Z_VEL  IMU_YAW  IMU_PITCH  IMU_ROLL  "
                 "IMU_X  IMU_Y  IMU_Z\n")
        for i, t in enumerate(imu.t_ns.tolist()):
            a, w = imu.a[i], imu.w[i]
            vals = [a[0], a[1], a[2], w[2], w[1], w[0], *vel[i], *ypr[i], *truth.p[i]]
            fh.write(_stamp(t) + " " + " ".join(f"{v:.9f}" for v in vals) + "\n")
    lat0, lon0 = ORIGIN_LAT_LON
    with (root / f"{name}_all-sensors_GPS.txt").open("w") as fh:
        fh.write("% Time Lat Lon Alt fix #sats speed dir LocalX LocalY LocalZ rawlogID "
                 "GeocenX GeocenY GeocenZ GPSX GPSY GPSZ GPSVX GPSVY GPSVZ LocalVX LocalVY "
                 "LocalVZ SatTime\n")
        for t in np.arange(t0, t1, int(1e9 / gps_rate_hz)):
            p = body.interpolate(np.array([t], dtype=np.int64)).p[0]
            i = int(np.searchsorted(imu.t_ns, t))
            v = vel[min(i, len(vel) - 1)]
            lat = lat0 + p[1] / EARTH_RADIUS_M
            lon = lon0 + p[0] / (EARTH_RADIUS_M * np.cos(lat0))
            speed_kn = float(np.linalg.norm(v[:2])) / 0.514444
            course = float(np.degrees(np.arctan2(v[0], v[1])) % 360.0)
            vals = [lat, lon, 50.0 + p[2], 1, 8, speed_kn, course, p[0], p[1], p[2], 0,
                    *([0.0] * 13)]
            fh.write(_stamp(int(t)) + " " + " ".join(f"{x:.10g}" for x in vals) + "\n")
    return root
