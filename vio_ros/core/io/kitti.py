"""
KITTI odometry folders: ``image_0/*.png``, ``calib.txt``, ``times.txt``, optional ``poses.txt``.

The layout of KITTI's odometry benchmark (also used by the EISATS extract here):

- ``image_0/`` grey frames, one per line of ``times.txt``, in file-name order;
- ``times.txt`` one stamp per line [s] (from the first frame); they become the frame stamps [ns];
- ``calib.txt`` 3x4 projection matrices of the rectified cameras, 12 numbers per line, with or
  without ``P0:`` prefixes; the first (``P0``) is the left grey camera, its 3x3 block is K and the
  images are rectified (no distortion);
- ``poses.txt`` (optional) the camera-0 pose per frame (KITTI format) in the frame of the first
  image: the ground truth, with camera = body (``T_BS`` identity);
- ``speed_yawrate.csv`` (optional, EISATS) ``t_s,speed_mps,yaw_rate_radps`` per frame: a metric
  speed reference.

There is no IMU in this layout: the dataset's IMU is empty and ``vio_run`` runs the VO alone.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vio_ros.core.io.errors import DataError
from vio_ros.core.io.euroc import EurocDataset, SpeedReference
from vio_ros.core.io.formats import (
    CameraConfig,
    ImuData,
    _lines,
    parse_floats,
    read_kitti,
    read_seconds_stamps,
    stamp_ns_from_seconds,
)
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")


def is_kitti_folder(folder: str | Path) -> bool:
    """Tell whether ``folder`` has the KITTI odometry layout (``image_0/`` and ``times.txt``)."""
    root = Path(folder)
    return (root / "image_0").is_dir() and (root / "times.txt").is_file()


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """
    K (3x3) of camera 0 from a KITTI ``calib.txt`` (the first 3x4 matrix, ``P0:`` or not).

    A line is ``P0: p00 ... p23`` or just the 12 numbers; lines with another key (``Tr:``) are
    skipped. DataError names the file and line of a malformed matrix.
    """
    path = Path(path)
    for n, fields in _lines(path):
        key = None
        if fields and fields[0].endswith(":"):
            key, fields = fields[0][:-1], fields[1:]
        if key is not None and key != "P0":
            continue
        P = np.array(parse_floats(path, n, fields, 12, "row-major 3x4 projection")).reshape(3, 4)
        K = P[:, :3]
        if not (K[0, 0] > 0 and K[1, 1] > 0 and abs(K[2, 2] - 1.0) < 1e-6
                and abs(K[1, 0]) < 1e-9 and abs(K[2, 0]) < 1e-9 and abs(K[2, 1]) < 1e-9):
            raise DataError(path, "P0's 3x3 block is not an intrinsic matrix "
                                  "[fx 0 cx; 0 fy cy; 0 0 1]", n)
        return K
    raise DataError(path, "no P0 projection matrix")


def read_speed_csv(path: str | Path) -> SpeedReference:
    """``speed_yawrate.csv``: header, then ``t_s, speed_mps, yaw_rate_radps`` per line."""
    path = Path(path)
    t: list[int] = []
    v: list[float] = []
    for n, fields in _lines(path):
        if fields and fields[0] == "t_s":
            continue  # the header
        vals = parse_floats(path, n, fields, 3, "t_s, speed_mps, yaw_rate_radps")
        t_ns = stamp_ns_from_seconds(path, n, fields[0])
        if t and t_ns <= t[-1]:
            raise DataError(path, f"time stamp {t_ns} ns does not increase", n)
        if vals[1] < 0:
            raise DataError(path, f"speed {vals[1]} m/s is negative", n)
        t.append(t_ns)
        v.append(vals[1])
    return SpeedReference(np.array(t, dtype=np.int64), np.array(v))


def read_kitti_dataset(folder: str | Path) -> EurocDataset:
    """Read a KITTI odometry folder (errors name the missing or malformed file)."""
    root = Path(folder)
    if not root.is_dir():
        raise DataError(root, "not a directory")
    img_dir = root / "image_0"
    if not img_dir.is_dir():
        raise DataError(img_dir, "missing (expected a KITTI odometry folder with image_0/)")
    files = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise DataError(img_dir, "no images")
    stamps = read_seconds_stamps(root / "times.txt")
    if len(stamps) != len(files):
        raise DataError(root / "times.txt", f"{len(stamps)} stamps for {len(files)} images in "
                                            f"{img_dir}")
    K = read_kitti_calib(root / "calib.txt")
    first = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise DataError(files[0], "missing or not a readable image")
    h, w = first.shape
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9) if len(stamps) > 1 else 0.0
    camera = CameraConfig(intrinsics=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]),
                          distortion=np.zeros(4), resolution=(w, h), rate_hz=rate)
    gt: Trajectory | None = None
    if (root / "poses.txt").is_file():
        gt = read_kitti(root / "poses.txt", root / "times.txt")
    speed = read_speed_csv(root / "speed_yawrate.csv") \
        if (root / "speed_yawrate.csv").is_file() else None
    imu = ImuData(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    return EurocDataset(root, stamps, files, camera, imu, ImuNoise(), gt, speed)
