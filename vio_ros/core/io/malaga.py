"""
The Málaga urban dataset's extract layout: discovery, readers, sanity checks, and a writer.

See ../shared/docs/malaga_format.md. Readers raise :class:`DataError` naming the file and line.
The writer produces the same layout from simulated data (the project's fixtures).
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.eskf import ImuSample
from vio_ros.core.geometry import Array
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import parse_floats, read_text, stamp_ns_from_seconds

IMAGE_RE = re.compile(r"^img_CAMERA1_(\d+\.\d+)_(left|right)\.jpg$")
DEFAULT_GYRO_COLUMNS = (6, 5, 4)  # gyro x, y, z = ROLL_VEL, PITCH_VEL, YAW_VEL (Time = 0)
MALAGA_INTRINSICS = (621.18428, 621.18428, 404.0076, 309.05989)  # fx, fy, cx, cy [px]
MALAGA_BASELINE_M = 0.11947
MALAGA_RESOLUTION = (800, 600)


@dataclass
class MalagaExtract:
    """The files of one extract folder."""

    root: Path
    name: str
    images_dir: Path
    imu_file: Path
    gps_file: Path | None
    left: list[tuple[int, Path]] = field(default_factory=list)  # (stamp [ns], file)
    right: list[tuple[int, Path]] = field(default_factory=list)


@dataclass
class MalagaImu:
    """IMU rows: t_ns (N,), gyro (N, 3) [rad/s] and accel (N, 3) [m/s^2] in the vehicle frame."""

    t_ns: NDArray[np.int64]
    gyro: Array
    accel: Array


@dataclass
class MalagaGps:
    """GPS rows: t_ns, lat/lon [rad], alt [m], fix code, satellites, Local X/Y/Z [m]."""

    t_ns: NDArray[np.int64]
    lat: Array
    lon: Array
    alt: Array
    fix: NDArray[np.int64]
    sats: NDArray[np.int64]
    local: Array


def find_extract(root: str | Path) -> MalagaExtract:
    """Locate the images folder, the IMU and GPS files and the image stamps of an extract."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "not a directory")
    imu = sorted(root.glob("*_all-sensors_IMU.txt"))
    if not imu:
        raise DataError(root, "no *_all-sensors_IMU.txt")
    name = imu[0].name[: -len("_all-sensors_IMU.txt")]
    candidates = [root / f"{name}_rectified_800x600_Images",
                  root / f"{name}_rectified_a=0_800x600_Images"]
    images = next((c for c in candidates if c.is_dir()), None)
    if images is None:
        raise DataError(root, f"no {candidates[0].name} (or {candidates[1].name}) folder")
    gps = root / f"{name}_all-sensors_GPS.txt"
    ext = MalagaExtract(root, name, images, imu[0], gps if gps.exists() else None)
    for p in sorted(images.iterdir()):
        m = IMAGE_RE.match(p.name)
        if m is None:
            continue
        t = stamp_ns_from_seconds(p, 0, m.group(1))
        (ext.left if m.group(2) == "left" else ext.right).append((t, p))
    if not ext.left:
        raise DataError(images, "no img_CAMERA1_<time>_left.jpg images")
    ext.left.sort()
    ext.right.sort()
    for side in (ext.left, ext.right):
        for (t0, _), (t1, p1) in itertools.pairwise(side):
            if t1 <= t0:
                raise DataError(p1, "image stamp does not increase")
    return ext


def _rows(path: Path, columns: int) -> list[tuple[int, list[str]]]:
    text = read_text(path)
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith(("%", "#")) or (n == 1 and not s[0].isdigit()):
            continue  # the header line
        f = s.split()
        if len(f) != columns:
            raise DataError(path, f"expected {columns} columns, found {len(f)}", n)
        out.append((n, f))
    if not out:
        raise DataError(path, "no data lines")
    return out


def _table(path: Path, columns: int) -> tuple[NDArray[np.int64], Array]:
    """Stamps (N,) [ns] and the other columns (N, columns - 1) of a whitespace table."""
    t: list[int] = []
    rows: list[list[float]] = []
    for n, f in _rows(path, columns):
        t_ns = stamp_ns_from_seconds(path, n, f[0])
        if t and t_ns <= t[-1]:
            raise DataError(path, f"time stamp {f[0]} s does not increase", n)
        t.append(t_ns)
        rows.append(parse_floats(path, n, f[1:], columns - 1, "values after the stamp"))
    return np.array(t, dtype=np.int64), np.array(rows)


def read_malaga_imu(path: str | Path,
                    gyro_columns: tuple[int, int, int] = DEFAULT_GYRO_COLUMNS) -> MalagaImu:
    """
    Read ``*_all-sensors_IMU.txt`` (16 columns).

    ``gyro_columns``: the columns (Time = 0) holding the rates about x, y, z (default ROLL_VEL,
    PITCH_VEL, YAW_VEL); a negative column number flips that axis.
    """
    path = Path(path)
    t, a = _table(path, 16)
    cols = [abs(c) - 1 for c in gyro_columns]
    signs = np.array([1.0 if c > 0 else -1.0 for c in gyro_columns])
    imu = MalagaImu(t, a[:, cols] * signs, a[:, 0:3])
    for k in range(len(t)):
        problem = ImuSample(int(t[k]), imu.gyro[k], imu.accel[k]).problem()
        if problem is not None:  # name the line: the table's rows are the data lines, in order
            n = next(line for i, (line, _) in enumerate(_rows(path, 16)) if i == k)
            raise DataError(path, problem, n)
    return imu


def read_malaga_gps(path: str | Path) -> MalagaGps:
    """Read ``*_all-sensors_GPS.txt`` (25 columns)."""
    t, a = _table(Path(path), 25)
    return MalagaGps(t, a[:, 0], a[:, 1], a[:, 2],
                     a[:, 3].astype(np.int64), a[:, 4].astype(np.int64), a[:, 7:10])


def sanity_checks(ext: MalagaExtract, imu: MalagaImu, gps: MalagaGps | None) -> list[str]:
    """Run the format page's checks; return the problems found (empty = all good)."""
    problems: list[str] = []
    # standstill: the first 0.5 s with the smallest gyro activity
    n0 = max(5, int(np.searchsorted(imu.t_ns, imu.t_ns[0] + 500_000_000)))
    a0 = imu.accel[:n0].mean(axis=0)
    if abs(float(np.linalg.norm(a0)) - 9.8) > 0.5:
        problems.append(f"{ext.imu_file}: accelerometer norm {np.linalg.norm(a0):.2f} m/s^2 "
                        "at the start, not ~9.8 (not standing still, or wrong units)")
    elif a0[2] < 0.8 * np.linalg.norm(a0):
        problems.append(f"{ext.imu_file}: gravity reads {np.round(a0, 2)} at the start, not +z "
                        "(axis mapping)")
    if gps is not None and len(gps.t_ns) >= 5:
        d = np.diff(gps.local[:, :2], axis=0)
        moving = np.linalg.norm(d, axis=1) > 0.5
        if moving.sum() >= 3:
            heading = np.unwrap(np.arctan2(d[moving, 1], d[moving, 0]))
            t_h = gps.t_ns[1:][moving]
            dh = float(heading[-1] - heading[0])
            sel = (imu.t_ns >= t_h[0]) & (imu.t_ns <= t_h[-1])
            yaw = float(np.sum(imu.gyro[sel][:-1, 2] * np.diff(imu.t_ns[sel]) * 1e-9)) \
                if sel.sum() > 2 else 0.0
            if abs(dh) > 0.5 and np.sign(yaw) != np.sign(dh):
                problems.append(f"{ext.imu_file}: integrated yaw rate {yaw:+.2f} rad but GPS "
                                f"heading changed {dh:+.2f} rad: the gyro z axis is flipped or "
                                "permuted (see --gyro-axes)")
    t_img = np.array([t for t, _ in ext.left], dtype=np.int64)
    if t_img[0] < imu.t_ns[0] or t_img[-1] > imu.t_ns[-1]:
        problems.append(f"{ext.images_dir}: images ({t_img[0] * 1e-9:.3f}..{t_img[-1] * 1e-9:.3f}"
                        f" s) fall outside the IMU span ({imu.t_ns[0] * 1e-9:.3f}.."
                        f"{imu.t_ns[-1] * 1e-9:.3f} s)")
    for label, t in (("IMU", imu.t_ns), ("left images", t_img)):
        if len(t) > 2:
            dt = np.diff(t)
            gaps = int(np.sum(dt > 5 * np.median(dt)))
            if gaps:
                problems.append(f"{label}: {gaps} gap(s) longer than 5x the median period")
    return problems
