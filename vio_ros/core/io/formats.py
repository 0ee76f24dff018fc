"""
Readers and writers of the standard formats: EuRoC/ASL CSV, TUM, KITTI, Kalibr YAML.

Readers validate as they parse and raise :class:`DataError` naming the file and line for a wrong
column count, a non-number, NaN/Inf, a non-unit quaternion and stamps that do not increase.
Writers write to a temporary name and rename, so an interrupted write leaves nothing half-written.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from vio_ros.core.distortion import check_distortion, distortion_model
from vio_ros.core.eskf import ImuSample
from vio_ros.core.geometry import Array, quat_normalize, rot_to_quat
from vio_ros.core.io.errors import DataError
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory

_SPLIT = re.compile(r"[,\s]+")


@dataclass
class ImuData:
    """IMU samples: ``t_ns`` (N,) int64, ``w`` (N, 3) [rad/s], ``a`` (N, 3) [m/s^2], frame I."""

    t_ns: NDArray[np.int64]
    w: Array
    a: Array

    def __len__(self) -> int:
        return len(self.t_ns)

    def samples(self) -> Iterator[ImuSample]:
        """Iterate as ImuSample tuples."""
        for t, w, a in zip(self.t_ns.tolist(), self.w, self.a):
            yield ImuSample(int(t), w, a)


MAX_TIME_OFFSET_S = 10.0  # a larger camera-IMU time offset is a unit or clock error [s]
MAX_LEVER_ARM_M = 100.0  # a camera farther from the IMU than this is a unit or typing error [m]


def transform_problem(T: Array) -> str | None:
    """
    Say what makes ``T`` (4x4) no camera-in-IMU transform T_BS, else None.

    Finite, a rotation block (orthonormal to 1e-3, det > 0), [0 0 0 1] as its last row, and a
    lever arm within ``MAX_LEVER_ARM_M``.
    """
    if not np.all(np.isfinite(T)):
        return "has NaN or Inf"
    R = T[:3, :3]
    if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-3 or np.linalg.det(R) < 0.0:
        return "rotation block is not a rotation matrix"
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
        return f"last row is {T[3].tolist()}, not [0, 0, 0, 1]"
    lever = math.hypot(*T[:3, 3].tolist())  # (numpy's norm of 1e300 overflows; hypot's not)
    if lever > MAX_LEVER_ARM_M:
        return (f"translation of {lever:.4g} m is not a camera-IMU lever arm (at most "
                f"{MAX_LEVER_ARM_M:g} m)")
    return None


@dataclass
class CameraConfig:
    """Camera yaml (EuRoC/Kalibr style). ``T_BS`` (4x4): camera (sensor) pose in the body/IMU."""

    T_BS: Array = field(default_factory=lambda: np.eye(4))
    intrinsics: Array = field(default_factory=lambda: np.zeros(4))  # fx, fy, cx, cy [px]
    distortion: Array = field(default_factory=lambda: np.zeros(4))  # k1, k2, p1, p2 (radtan)
    # or k1..k4 (equidistant)
    distortion_model: str = "radtan"  # "radtan" | "equidistant" (vio_ros.core.vo.camera)
    resolution: tuple[int, int] = (0, 0)  # width, height [px]
    rate_hz: float = 0.0
    time_offset_s: float = 0.0  # camera-IMU time offset: t_imu = t_cam + time_offset_s [s]

    @property
    def q_IC(self) -> Array:
        """Camera orientation in the IMU frame [w, x, y, z]."""
        return rot_to_quat(self.T_BS[:3, :3])

    @property
    def p_IC(self) -> Array:
        """Camera position in the IMU frame (3,) [m]."""
        return self.T_BS[:3, 3].copy()


# ---------------------------------------------------------------------- parsing helpers
def read_text(path: Path) -> str:
    """Read a UTF-8 text file; a missing or unreadable file raises DataError naming it."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"cannot read: {exc}") from None


def _lines(path: Path) -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment lines split into fields, with 1-based line numbers."""
    text = read_text(path)
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        out.append((n, [f for f in _SPLIT.split(s) if f]))
    if not out:
        raise DataError(path, "no data lines")
    return out


def parse_floats(path: Path, n: int, fields_: list[str], count: int, what: str) -> list[float]:
    """Parse ``count`` finite numbers of line ``n`` (errors name file, line and ``what``)."""
    if len(fields_) != count:
        raise DataError(path, f"expected {count} values ({what}), found {len(fields_)}", n)
    try:
        vals = [float(f) for f in fields_]
    except ValueError:
        raise DataError(path, f"not a number in {fields_!r}", n) from None
    if not all(np.isfinite(vals)):
        raise DataError(path, "NaN or Inf value", n)
    return vals


def stamp_ns_from_seconds(path: Path, n: int, text: str) -> int:
    """Parse a decimal seconds stamp exactly into integer ns (errors name file and line)."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise DataError(path, f"bad time stamp {text!r}", n) from None
    if not value.is_finite():
        raise DataError(path, "NaN or Inf time stamp", n)
    return int((value * 1_000_000_000).to_integral_value())


def _stamp_ns_int(path: Path, n: int, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise DataError(path, f"bad integer nanosecond stamp {text!r}", n) from None


def _check_increasing(path: Path, t_ns: list[int], line_numbers: list[int],
                      duplicates: str = "error") -> list[int]:
    """
    Raise on a decreasing stamp.

    Duplicates raise (``"error"``) or keep the last row (``"last"``). Returns the row indices kept.
    """
    keep: list[int] = []
    for i in range(len(t_ns)):
        if keep and t_ns[i] <= t_ns[keep[-1]]:
            if t_ns[i] == t_ns[keep[-1]] and duplicates == "last":
                keep[-1] = i
                continue
            raise DataError(path, f"time stamp {t_ns[i]} ns does not increase "
                                  f"(previous {t_ns[keep[-1]]} ns)", line_numbers[i])
        keep.append(i)
    return keep


def _check_quats(path: Path, q: Array, line_numbers: list[int]) -> Array:
    norms = np.linalg.norm(q, axis=1)
    bad = np.nonzero(np.abs(norms - 1.0) > 1e-2)[0]
    if len(bad):
        i = int(bad[0])
        raise DataError(path, f"quaternion norm {norms[i]:.4f} is not 1", line_numbers[i])
    return np.array([quat_normalize(x) for x in q]).reshape(-1, 4)


# ---------------------------------------------------------------------- readers
def read_euroc_imu(path: str | Path) -> ImuData:
    """EuRoC/ASL IMU CSV: ``t[ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]``."""
    path = Path(path)
    t: list[int] = []
    rows: list[list[float]] = []
    nums: list[int] = []
    for n, f in _lines(path):
        if len(f) != 7:
            raise DataError(path, f"expected 7 values (t[ns], w xyz, a xyz), found {len(f)}", n)
        t.append(_stamp_ns_int(path, n, f[0]))
        row = parse_floats(path, n, f[1:], 6, "w xyz, a xyz")
        problem = ImuSample(t[-1], np.array(row[:3]), np.array(row[3:])).problem()
        if problem is not None:
            raise DataError(path, problem, n)
        rows.append(row)
        nums.append(n)
    _check_increasing(path, t, nums)
    arr = np.array(rows)
    return ImuData(np.array(t, dtype=np.int64), arr[:, 0:3], arr[:, 3:6])


def read_euroc_groundtruth(path: str | Path) -> Trajectory:
    """Read a EuRoC state ground truth CSV (``t[ns], p xyz, q wxyz, ...``): body pose in W."""
    path = Path(path)
    t: list[int] = []
    rows: list[list[float]] = []
    nums: list[int] = []
    for n, f in _lines(path):
        if len(f) < 8:
            raise DataError(path, f"expected at least 8 values (t, p xyz, q wxyz), "
                                  f"found {len(f)}", n)
        t.append(_stamp_ns_int(path, n, f[0]))
        rows.append(parse_floats(path, n, f[1:8], 7, "p xyz, q wxyz"))
        nums.append(n)
    _check_increasing(path, t, nums)
    arr = np.array(rows)
    return Trajectory(np.array(t, dtype=np.int64), arr[:, :3],
                      _check_quats(path, arr[:, 3:7], nums))


def read_tum(path: str | Path, duplicates: str = "error") -> Trajectory:
    """
    TUM trajectory: ``t[s] x y z qx qy qz qw`` per line.

    ``duplicates``: "error" (default) or "last" (keep the last of rows with equal stamps).
    """
    path = Path(path)
    t: list[int] = []
    rows: list[list[float]] = []
    nums: list[int] = []
    for n, f in _lines(path):
        if len(f) != 8:
            raise DataError(path, f"expected 8 values (t x y z qx qy qz qw), found {len(f)}", n)
        t.append(stamp_ns_from_seconds(path, n, f[0]))
        rows.append(parse_floats(path, n, f[1:], 7, "x y z qx qy qz qw"))
        nums.append(n)
    keep = _check_increasing(path, t, nums, duplicates)
    arr = np.array(rows)[keep]
    nums = [nums[i] for i in keep]
    q_xyzw = arr[:, 3:7]
    q = np.column_stack([q_xyzw[:, 3], q_xyzw[:, 0:3]])
    return Trajectory(np.array(t, dtype=np.int64)[keep], arr[:, :3],
                      _check_quats(path, q, nums))


def read_image_orientation(path: str | Path) -> Trajectory:
    """
    Per-frame image orientation (GoPro IORI): ``t[ns], frame_index, q_w, q_x, q_y, q_z``.

    ``q`` rotates camera-body coordinates into those of the (electronically stabilised) image,
    Hamilton. Returned as a Trajectory with zero positions; stamps must increase.
    """
    path = Path(path)
    t: list[int] = []
    rows: list[list[float]] = []
    nums: list[int] = []
    for n, f in _lines(path):
        if len(f) != 6:
            raise DataError(path, f"expected 6 values (t[ns] frame q_w q_x q_y q_z), found "
                                  f"{len(f)}", n)
        t.append(_stamp_ns_int(path, n, f[0]))
        rows.append(parse_floats(path, n, f[2:], 4, "q_w q_x q_y q_z"))
        nums.append(n)
    keep = _check_increasing(path, t, nums)
    q = np.array(rows)[keep]
    return Trajectory(np.array(t, dtype=np.int64)[keep], np.zeros((len(keep), 3)),
                      _check_quats(path, q, [nums[i] for i in keep]))


def read_seconds_stamps(path: str | Path) -> list[int]:
    """Read a times file (KITTI ``times.txt``): one stamp [s] per line -> int ns, increasing."""
    path = Path(path)
    t: list[int] = []
    nums: list[int] = []
    for n, f in _lines(path):
        if len(f) != 1:
            raise DataError(path, f"expected 1 value (seconds), found {len(f)}", n)
        t.append(stamp_ns_from_seconds(path, n, f[0]))
        nums.append(n)
    _check_increasing(path, t, nums)
    return t


def read_kitti(path: str | Path, times_path: str | Path) -> Trajectory:
    """KITTI poses (row-major 3x4 [R|t] per line) with a times file (seconds per line)."""
    path = Path(path)
    times_path = Path(times_path)
    poses = _lines(path)
    t = read_seconds_stamps(times_path)
    if len(t) != len(poses):
        raise DataError(times_path, f"{len(t)} stamps for {len(poses)} poses in {path}")
    p = np.zeros((len(poses), 3))
    q = np.zeros((len(poses), 4))
    for i, (n, f) in enumerate(poses):
        m = np.array(parse_floats(path, n, f, 12, "row-major 3x4 [R|t]")).reshape(3, 4)
        R = m[:, :3]
        if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-2 or np.linalg.det(R) < 0.0:
            raise DataError(path, "rotation part is not a rotation matrix", n)
        p[i] = m[:, 3]
        q[i] = rot_to_quat(R)
    return Trajectory(np.array(t, dtype=np.int64), p, q)


def read_trajectory(path: str | Path, fmt: str, times_path: str | Path | None = None,
                    duplicates: str = "error") -> Trajectory:
    """Read a trajectory in ``fmt`` = tum | kitti | euroc."""
    if fmt == "tum":
        return read_tum(path, duplicates)
    if fmt == "euroc":
        return read_euroc_groundtruth(path)
    if fmt == "kitti":
        if times_path is None:
            raise DataError(path, "KITTI poses need a times file")
        return read_kitti(path, times_path)
    raise DataError(path, f"unknown trajectory format '{fmt}' (tum, kitti, euroc)")


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but a key given twice in one mapping is an error (not the last)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:  # the keys written here (a merge's may be overridden)
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                twice = key in seen
            except TypeError:  # an unhashable key: the base class names it
                break
            if twice:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep)


def load_yaml(path: str | Path) -> Any:
    """
    Parse a YAML file: DataError naming it (and the line) when unreadable or malformed.

    A key given twice in one mapping is malformed (PyYAML would keep the last silently); an
    OpenCV ``%YAML:1.0`` header is accepted. Returns the document (None when empty).
    """
    path = Path(path)
    text = read_text(path)
    text = re.sub(r"^%YAML:1\.0\s*$", "", text, count=1, flags=re.MULTILINE)  # OpenCV header
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no arbitrary objects
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        raise DataError(path, f"invalid YAML: {getattr(exc, 'problem', exc)}", line) from None


def _load_yaml(path: Path) -> dict[str, Any]:
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise DataError(path, "expected a mapping at the top level")
    return data


def _number(path: Path, data: dict[str, Any], key: str, positive: bool = True) -> float:
    if key not in data:
        raise DataError(path, f"missing '{key}'")
    value = data[key]
    if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
        with suppress(ValueError):
            value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise DataError(path, f"'{key}' = {value!r} is not a finite number")
    if positive and value <= 0.0:
        raise DataError(path, f"'{key}' = {value!r} must be > 0")
    return float(value)


def _matrix4(path: Path, data: dict[str, Any], key: str) -> Array:
    if key not in data:
        return np.eye(4)
    m = data[key]
    values = m.get("data") if isinstance(m, dict) else m
    try:
        arr = np.array(values, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise DataError(path, f"'{key}' must hold 16 numbers (4x4, row-major)") from None
    problem = transform_problem(arr)
    if problem is not None:
        raise DataError(path, f"'{key}' {problem}")
    return arr


def read_imu_yaml(path: str | Path) -> ImuNoise:
    """Kalibr-style imu.yaml: noise densities and random walks, rate_hz (optional, 200)."""
    path = Path(path)
    data = _load_yaml(path)
    return ImuNoise(
        accel_noise_density=_number(path, data, "accelerometer_noise_density"),
        gyro_noise_density=_number(path, data, "gyroscope_noise_density"),
        accel_random_walk=_number(path, data, "accelerometer_random_walk"),
        gyro_random_walk=_number(path, data, "gyroscope_random_walk"),
        rate_hz=_number(path, data, "rate_hz") if "rate_hz" in data else 200.0,
    )


def read_camera_yaml(path: str | Path) -> CameraConfig:
    """EuRoC/Kalibr camera yaml: ``T_BS`` (camera in body), intrinsics, distortion, resolution."""
    path = Path(path)
    data = _load_yaml(path)
    cfg = CameraConfig(T_BS=_matrix4(path, data, "T_BS"))
    if "intrinsics" in data:
        try:
            cfg.intrinsics = np.array(data["intrinsics"], dtype=np.float64).reshape(4)
        except (TypeError, ValueError):
            raise DataError(path, "'intrinsics' must be [fx, fy, cx, cy]") from None
    if "distortion_coefficients" in data:
        try:
            cfg.distortion = np.array(data["distortion_coefficients"], dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise DataError(path, "'distortion_coefficients' must be numbers") from None
    if "camera_model" in data and str(data["camera_model"]).lower() != "pinhole":
        raise DataError(path, f"camera_model '{data['camera_model']}' is not supported "
                              "(pinhole)")
    if "distortion_model" in data:
        cfg.distortion_model = distortion_model(str(data["distortion_model"]),
                                                f"{path}: distortion_model")
    check_distortion(cfg.distortion_model, cfg.distortion, f"{path}: distortion_coefficients")
    if "resolution" in data:
        res = data["resolution"]
        if not (isinstance(res, list) and len(res) == 2):
            raise DataError(path, "'resolution' must be [width, height]")
        cfg.resolution = (int(res[0]), int(res[1]))
    if "rate_hz" in data:
        cfg.rate_hz = _number(path, data, "rate_hz")
    if "time_offset_s" in data:
        cfg.time_offset_s = _number(path, data, "time_offset_s", positive=False)
        if abs(cfg.time_offset_s) > MAX_TIME_OFFSET_S:
            raise DataError(path, f"'time_offset_s' = {cfg.time_offset_s} s is not a camera-IMU "
                                  f"offset (|offset| <= {MAX_TIME_OFFSET_S:g} s)")
    return cfg


# ---------------------------------------------------------------------- writers
@contextmanager
def atomic_write(path: str | Path) -> Iterator[IO[str]]:
    """Open a temporary file next to ``path``; rename it onto ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            yield fh
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write ``t[s] x y z qx qy qz qw`` lines (stamps with 9 decimals)."""
    with atomic_write(path) as fh:
        fh.write("# timestamp[s] tx ty tz qx qy qz qw\n")
        for t, p, q in zip(traj.t_ns.tolist(), traj.p, traj.q):
            fh.write(f"{t // 1_000_000_000}.{t % 1_000_000_000:09d} {p[0]:.9f} {p[1]:.9f} "
                     f"{p[2]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n")


def write_euroc_imu(path: str | Path, imu: ImuData) -> None:
    """Write an EuRoC/ASL IMU CSV."""
    with atomic_write(path) as fh:
        fh.write("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                 "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
        for t, w, a in zip(imu.t_ns.tolist(), imu.w, imu.a):
            fh.write(f"{t},{w[0]:.12g},{w[1]:.12g},{w[2]:.12g},{a[0]:.12g},{a[1]:.12g},"
                     f"{a[2]:.12g}\n")


def write_imu_yaml(path: str | Path, noise: ImuNoise, comment: str = "") -> None:
    """Write a Kalibr-style imu.yaml."""
    with atomic_write(path) as fh:
        fh.write("%YAML:1.0\nsensor_type: imu\n")
        fh.write(f"comment: {comment or 'vio_ros'}\n")
        fh.write("T_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,"
                 " 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n")
        fh.write(f"rate_hz: {noise.rate_hz:g}\n")
        fh.write(f"gyroscope_noise_density: {noise.gyro_noise_density:.6e}\n")
        fh.write(f"gyroscope_random_walk: {noise.gyro_random_walk:.6e}\n")
        fh.write(f"accelerometer_noise_density: {noise.accel_noise_density:.6e}\n")
        fh.write(f"accelerometer_random_walk: {noise.accel_random_walk:.6e}\n")


def write_camera_yaml(path: str | Path, cam: CameraConfig, comment: str = "") -> None:
    """Write a EuRoC-style camera yaml with ``T_BS``."""
    data = ", ".join(f"{v:.12g}" for v in cam.T_BS.reshape(-1))
    with atomic_write(path) as fh:
        fh.write("%YAML:1.0\nsensor_type: camera\n")
        fh.write(f"comment: {comment or 'vio_ros'}\n")
        fh.write(f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\n")
        if cam.rate_hz > 0:
            fh.write(f"rate_hz: {cam.rate_hz:g}\n")
        if cam.resolution != (0, 0):
            fh.write(f"resolution: [{cam.resolution[0]}, {cam.resolution[1]}]\n")
        fh.write("camera_model: pinhole\n")
        fh.write(f"intrinsics: [{', '.join(f'{v:.12g}' for v in cam.intrinsics)}]\n")
        kalibr = "equidistant" if cam.distortion_model == "equidistant" else "radial-tangential"
        fh.write(f"distortion_model: {kalibr}\n")
        fh.write(f"distortion_coefficients: [{', '.join(f'{v:.12g}' for v in cam.distortion)}]\n")
        if cam.time_offset_s != 0.0:
            fh.write("# camera-IMU time offset: t_imu = t_cam + time_offset_s\n")
            fh.write(f"time_offset_s: {cam.time_offset_s:.9f}\n")
