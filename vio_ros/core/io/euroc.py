"""
EuRoC/ASL dataset folders: ``mav0/{cam0,imu0,state_groundtruth_estimate0}``.

A folder may be the dataset root (holding ``mav0``) or ``mav0`` itself. The ground truth is
``state_groundtruth_estimate0/data.csv`` or, failing that, a ``groundtruth.tum`` next to ``cam0``.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import (
    CameraConfig,
    ImuData,
    _lines,
    _stamp_ns_int,
    read_camera_yaml,
    read_euroc_groundtruth,
    read_euroc_imu,
    read_imu_yaml,
    read_tum,
)
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory


class UnreadableImageError(DataError):
    """A frame's file is missing, empty, truncated or not an image (the error names it)."""


@dataclass
class SpeedReference:
    """A vehicle's speed channel: ``t_ns`` (N,) int64 stamps, ``speed`` (N,) [m/s]."""

    t_ns: NDArray[np.int64]
    speed: NDArray[np.float64]

    def distance(self, t0_ns: int, t1_ns: int) -> float:
        """Distance [m] driven from t0 to t1: the trapezoid integral of the (interpolated) speed."""
        if t1_ns <= t0_ns:
            return 0.0
        inner = (self.t_ns > t0_ns) & (self.t_ns < t1_ns)
        t = np.concatenate([[t0_ns], self.t_ns[inner], [t1_ns]]).astype(np.float64)
        v = np.interp(t, self.t_ns.astype(np.float64), self.speed)
        return float(np.trapezoid(v, t * 1e-9))


@dataclass
class EurocDataset:
    """
    Camera frames (stamps [ns] and files), IMU, sensors and the optional body truth.

    The IMU may be empty (a camera-only folder such as KITTI's odometry layout); ``speed`` is an
    optional speed channel (EISATS) as a metric reference.
    """

    root: Path
    frame_ns: list[int]
    frame_files: list[Path]
    camera: CameraConfig
    imu: ImuData
    noise: ImuNoise
    gt: Trajectory | None
    speed: SpeedReference | None = None

    @property
    def has_imu(self) -> bool:
        """Tell whether the folder holds IMU samples (else the VO runs alone)."""
        return len(self.imu) > 0

    def image(self, k: int) -> NDArray[np.uint8]:
        """
        Read frame k as a grey (H, W) uint8 array.

        DataError names an unreadable file, or one whose size is not the camera's.
        """
        path = self.frame_files[k]
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise UnreadableImageError(path, "missing or not a readable image")
        return check_image_size(np.asarray(img, dtype=np.uint8), self.camera, path)

    def images(self, prefetch: int = 4) -> Iterator[NDArray[np.uint8]]:
        """
        Yield every frame in order, decoded ``prefetch`` frames ahead on a reader thread.

        PNG decoding (cv2 releases the GIL) then overlaps the processing of earlier frames. A
        reader error is raised here, at the frame it concerns.
        """
        for _, img in self._read(prefetch, None):
            yield img

    def stamped_images(self, skipped: list[Path], prefetch: int = 4,
                       ) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """
        Yield (stamp [ns], frame) in order, passing over the files that cannot be read.

        Each unreadable frame's file (:class:`UnreadableImageError`: missing, empty, truncated, not
        an image) is appended to ``skipped`` instead; a frame of another size is still an
        error (the camera does not match). As :meth:`images` otherwise.
        """
        for k, img in self._read(prefetch, skipped):
            yield self.frame_ns[k], img

    def _read(self, prefetch: int, skipped: list[Path] | None,
              ) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """Yield (index, frame), decoded ahead on a reader thread (see :meth:`stamped_images`)."""
        q: queue.Queue[tuple[int, NDArray[np.uint8]] | DataError | None] = \
            queue.Queue(maxsize=prefetch)
        stop = threading.Event()

        def read() -> None:
            for k in range(len(self.frame_files)):
                if stop.is_set():
                    return
                try:
                    item: tuple[int, NDArray[np.uint8]] | DataError | None = (k, self.image(k))
                except UnreadableImageError as exc:
                    if skipped is not None:
                        skipped.append(self.frame_files[k])
                        continue
                    item = exc
                except DataError as exc:
                    item = exc
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if isinstance(item, DataError):
                    return
            q.put(None)

        reader = threading.Thread(target=read, name="vio_ros_image_reader", daemon=True)
        reader.start()
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                if isinstance(item, DataError):
                    raise item
                yield item
        finally:
            stop.set()

    def window(self, start_s: float, duration_s: float | None) -> EurocDataset:
        """Cut to the frames and IMU from ``start_s`` after the first frame, for ``duration_s``."""
        t0 = self.frame_ns[0] + int(start_s * 1e9)
        t1 = t0 + int(duration_s * 1e9) if duration_s is not None else None
        keep = [k for k, t in enumerate(self.frame_ns) if t >= t0 and (t1 is None or t <= t1)]
        if len(keep) < 2:
            raise DataError(self.root, f"fewer than 2 frames in --start {start_s} "
                                       f"--duration {duration_s}")
        a, b = self.frame_ns[keep[0]], self.frame_ns[keep[-1]]
        m = (self.imu.t_ns >= a - 1_000_000_000) & (self.imu.t_ns <= b)
        imu = ImuData(self.imu.t_ns[m], self.imu.w[m], self.imu.a[m])
        return EurocDataset(self.root, [self.frame_ns[k] for k in keep],
                            [self.frame_files[k] for k in keep], self.camera, imu, self.noise,
                            self.gt, self.speed)


def check_image_size(img: NDArray[np.uint8], camera: CameraConfig,
                     where: str | Path) -> NDArray[np.uint8]:
    """
    Return the grey image ``img`` (H, W) if its size is the camera's (or the camera has none).

    Else raise DataError at ``where`` (the file, or a bag's topic and stamp).
    """
    w, h = camera.resolution
    if w > 0 and h > 0 and img.shape[:2] != (h, w):
        raise DataError(where, f"size {img.shape[1]}x{img.shape[0]} differs from the camera's "
                               f"{w}x{h}")
    return img


def read_frame_list(path: Path) -> tuple[list[int], list[Path]]:
    """``cam0/data.csv``: ``timestamp [ns], filename`` per line; stamps must increase."""
    stamps: list[int] = []
    files: list[Path] = []
    for n, fields in _lines(path):
        if len(fields) != 2:
            raise DataError(path, f"expected 'timestamp,filename', found {len(fields)} fields", n)
        t = _stamp_ns_int(path, n, fields[0])
        if stamps and t <= stamps[-1]:
            raise DataError(path, f"time stamp {t} does not increase", n)
        stamps.append(t)
        files.append(path.parent / "data" / fields[1])
    return stamps, files


def read_euroc_dataset(folder: str | Path) -> EurocDataset:
    """Read a EuRoC/ASL folder (errors name the missing or malformed file)."""
    root = Path(folder)
    if not root.is_dir():
        raise DataError(root, "not a directory")
    mav = root / "mav0" if (root / "mav0").is_dir() else root
    cam_dir, imu_dir = mav / "cam0", mav / "imu0"
    for d in (cam_dir, imu_dir):
        if not d.is_dir():
            raise DataError(d, "missing (expected a EuRoC/ASL folder with cam0/ and imu0/)")
    stamps, files = read_frame_list(cam_dir / "data.csv")
    camera = read_camera_yaml(cam_dir / "sensor.yaml")
    if camera.resolution[0] <= 0 or not np.all(camera.intrinsics > 0):
        raise DataError(cam_dir / "sensor.yaml", "needs 'intrinsics' and 'resolution'")
    imu = read_euroc_imu(imu_dir / "data.csv")
    noise = read_imu_yaml(imu_dir / "sensor.yaml")
    gt: Trajectory | None = None
    if (mav / "state_groundtruth_estimate0" / "data.csv").is_file():
        gt = read_euroc_groundtruth(mav / "state_groundtruth_estimate0" / "data.csv")
    elif (mav / "groundtruth.tum").is_file():
        gt = read_tum(mav / "groundtruth.tum")
    return EurocDataset(root, stamps, files, camera, imu, noise, gt)
