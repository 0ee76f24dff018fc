"""
Test the Málaga extract -> rosbag2 converter.

Round trip on a generated extract, every error case, no partial output.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from vio_ros.core.io.errors import DataError
from vio_ros.core.io.malaga import find_extract, read_malaga_gps, read_malaga_imu
from vio_ros.core.options import ImuNoise
from vio_ros.core.sim.imu_synth import SynthOptions, builtin_drive, synthesize_imu
from vio_ros.core.sim.malaga_writer import write_malaga_extract
from vio_ros.tools import malaga_to_bag

TS = get_typestore(Stores.ROS2_JAZZY)
NAME = "malaga-urban-dataset-extract-99"


@pytest.fixture(scope="module")
def extract(tmp_path_factory: pytest.TempPathFactory) -> Path:
    body = builtin_drive(30.0, 100.0, seed=4)
    imu, truth = synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=100.0, seed=2))
    return write_malaga_extract(tmp_path_factory.mktemp("mx"), NAME, truth, imu,
                                image_rate_hz=2.0)


def copy(extract: Path, tmp_path: Path) -> Path:
    dst = tmp_path / NAME
    shutil.copytree(extract, dst)
    return dst


def read_bag(path: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    with Reader(path) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, TS.deserialize_cdr(raw, conn.msgtype)))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip(extract: Path, tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "bag"
    assert malaga_to_bag.main([str(extract), "-o", str(bag), "--storage", storage,
                               "--stereo"]) == 0
    msgs = read_bag(bag)
    ext = find_extract(extract)
    imu = read_malaga_imu(ext.imu_file)
    assert len(msgs["/imu/data"]) == len(imu.t_ns)
    t0, m0 = msgs["/imu/data"][10]
    assert t0 == imu.t_ns[10]
    assert m0.header.stamp.sec * 10**9 + m0.header.stamp.nanosec == imu.t_ns[10]
    assert m0.header.frame_id == "imu_link"
    np.testing.assert_allclose([m0.angular_velocity.x, m0.angular_velocity.y,
                                m0.angular_velocity.z], imu.gyro[10], atol=1e-9)
    np.testing.assert_allclose(m0.linear_acceleration.z, imu.accel[10, 2], atol=1e-9)
    assert m0.orientation_covariance[0] == -1.0  # REP-145: no orientation
    assert m0.angular_velocity_covariance[0] > 0
    assert len(msgs["/camera/image_raw"]) == len(ext.left) == len(msgs["/camera/camera_info"])
    assert len(msgs["/camera_right/image_raw"]) == len(ext.right)
    t_img, img = msgs["/camera/image_raw"][3]
    ref = cv2.imread(str(ext.left[3][1]), cv2.IMREAD_GRAYSCALE)
    assert ref is not None
    assert img.encoding == "mono8" and (img.height, img.width) == ref.shape
    np.testing.assert_array_equal(np.asarray(img.data).reshape(ref.shape), ref)
    assert t_img == ext.left[3][0]
    info = msgs["/camera/camera_info"][0][1]
    assert info.k[0] == pytest.approx(621.18428) and info.width == 800
    right_info = msgs["/camera_right/camera_info"][0][1]
    assert right_info.p[3] == pytest.approx(-621.18428 * 0.11947)
    gps = read_malaga_gps(ext.gps_file)  # type: ignore[arg-type]
    fix = msgs["/gps/fix"][2][1]
    assert fix.latitude == pytest.approx(np.degrees(gps.lat[2]))
    gt = msgs["/ground_truth/odometry"][2][1]
    assert gt.pose.pose.position.x == pytest.approx(gps.local[2, 0])


def test_compressed_passthrough_and_time_window(extract: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    assert malaga_to_bag.main([str(extract), "-o", str(bag), "--compressed", "--start", "5",
                               "--duration", "10"]) == 0
    msgs = read_bag(bag)
    ext = find_extract(extract)
    t_imu = [t for t, _ in msgs["/imu/data"]]
    assert (t_imu[-1] - t_imu[0]) * 1e-9 == pytest.approx(10.0, abs=0.02)
    assert (t_imu[0] - read_malaga_imu(ext.imu_file).t_ns[0]) * 1e-9 == pytest.approx(5, abs=0.02)
    t, c = msgs["/camera/image_raw/compressed"][0]
    files = dict(ext.left)
    assert c.format == "jpeg" and bytes(c.data) == files[t].read_bytes()


def run(args: list[str]) -> tuple[int, str]:
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "vio_ros.tools.malaga_to_bag", *args],
                         capture_output=True, text=True, timeout=120)
    assert "Traceback" not in res.stderr
    return res.returncode, res.stderr


def test_flipped_gyro_axis_is_reported_and_nothing_written(extract: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    rc, err = run([str(extract), "-o", str(bag), "--gyro-axes", "6,5,-4"])
    assert rc == 2 and "gyro z axis is flipped" in err and "sanity check" in err
    assert not bag.exists() and not list(tmp_path.glob(".*partial*"))
    assert run([str(extract), "-o", str(bag), "--gyro-axes", "6,5,-4", "--force"])[0] == 0


@pytest.mark.parametrize(("edit", "message"), [
    ("imu_line", "IMU.txt:3: expected 16 columns"),
    ("imu_nan", "IMU.txt:4: NaN or Inf"),
    ("imu_back", "IMU.txt:5: time stamp"),
    ("imu_gyro_range", "IMU.txt:6: angular rate 1e+04 rad/s beyond 100 rad/s"),
    ("imu_accel_range", "IMU.txt:7: specific force 1e+06 m/s^2 beyond 5000 m/s^2"),
    ("no_images", "_rectified_800x600_Images (or"),
    ("no_imu", "no *_all-sensors_IMU.txt"),
])
def test_malformed_extracts_name_file_and_line(extract: Path, tmp_path: Path, edit: str,
                                               message: str) -> None:
    root = copy(extract, tmp_path)
    imu_file = root / f"{NAME}_all-sensors_IMU.txt"
    lines = imu_file.read_text().splitlines()
    if edit == "imu_line":
        lines[2] = lines[2] + " 1.0"
    elif edit == "imu_nan":
        f = lines[3].split()
        f[2] = "nan"
        lines[3] = " ".join(f)
    elif edit == "imu_back":
        lines[4] = lines[2]
    elif edit in ("imu_gyro_range", "imu_accel_range"):  # finite, but no IMU measures it
        k, col, value = (5, 4, "1e4") if edit == "imu_gyro_range" else (6, 1, "-1e6")
        f = lines[k].split()
        f[col] = value  # column 4: ROLL_VEL (a gyro axis); column 1: accel x
        lines[k] = " ".join(f)
    elif edit == "no_images":
        shutil.rmtree(root / f"{NAME}_rectified_800x600_Images")
    elif edit == "no_imu":
        imu_file.unlink()
    if imu_file.exists():
        imu_file.write_text("\n".join(lines) + "\n")
    bag = tmp_path / "bag"
    rc, err = run([str(root), "-o", str(bag)])
    assert rc == 2 and message in err, err
    assert not bag.exists()


@pytest.mark.parametrize(("window", "says"), [
    (["--start", "-1"], "--start: -1.0: seconds from the extract's start, >= 0"),
    (["--start", "nan"], "argument --start: 'nan' is not a finite number"),  # were tracebacks
    (["--duration", "inf"], "argument --duration: 'inf' is not a finite number"),
    (["--duration", "-5"], "--duration: -5.0"),  # converted everything before
    (["--start", "1e9"], "--start: 1000000000.0 s: past the extract's end (30.0 s of IMU)"),
    (["--start", "29.8"], "the window [29.8 s, end] holds 21 IMU samples and 0 images"),
])
def test_a_window_with_nothing_to_convert_is_one_line_and_no_bag(
        extract: Path, tmp_path: Path, window: list[str], says: str) -> None:
    bag = tmp_path / "bag"
    rc, err = run([str(extract), "-o", str(bag), *window])
    assert rc == 2 and says in err, err
    assert not bag.exists() and not list(tmp_path.glob(".bag*"))


def test_existing_output_is_refused(extract: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    rc, err = run([str(extract), "-o", str(bag)])
    assert rc == 2 and "exists already" in err


def test_interrupted_conversion_leaves_no_bag(extract: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    real = malaga_to_bag._write

    def failing(*a: object) -> None:
        calls["n"] += 1
        if calls["n"] > 500:
            raise KeyboardInterrupt
        real(*a)  # type: ignore[arg-type]

    monkeypatch.setattr(malaga_to_bag, "_write", failing)
    bag = tmp_path / "bag"
    assert malaga_to_bag.main([str(extract), "-o", str(bag)]) == 130
    assert not bag.exists() and not list(tmp_path.glob(".*partial*"))


def test_extract_reader_accepts_the_a0_folder_name(extract: Path, tmp_path: Path) -> None:
    root = copy(extract, tmp_path)
    (root / f"{NAME}_rectified_800x600_Images").rename(
        root / f"{NAME}_rectified_a=0_800x600_Images")
    ext = find_extract(root)
    assert ext.images_dir.name.endswith("a=0_800x600_Images") and ext.left and ext.right
    with pytest.raises(DataError, match="not a directory"):
        find_extract(tmp_path / "missing")


def test_no_sample_is_lost_at_the_real_epoch(tmp_path: Path) -> None:
    """Málaga stamps (~1.26e18 ns); the first image shares the first IMU stamp: counts equal."""
    body = builtin_drive(6.0, 100.0, seed=1)
    shift = 1_261_470_000_123_457_000 - int(body.t_ns[0])  # a real epoch, on the microsecond
    body.t_ns = body.t_ns + shift
    imu, truth = synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=100.0, seed=3))
    root = write_malaga_extract(tmp_path, NAME, truth, imu, image_rate_hz=5.0, stereo=False)
    ext = find_extract(root)
    t0 = int(imu.t_ns[0])
    first = f"img_CAMERA1_{t0 // 10**9}.{(t0 % 10**9) // 1000:06d}_left.jpg"
    shutil.copy(ext.left[0][1], ext.left[0][1].parent / first)
    listing = root / f"{NAME}_IMAGES.txt"
    listing.write_text(first + "\n" + listing.read_text())
    ext = find_extract(root)
    assert ext.left[0][0] == t0  # the first image at the first IMU stamp
    bag = tmp_path / "bag"
    assert malaga_to_bag.main([str(root), "-o", str(bag)]) == 0
    msgs = read_bag(bag)
    rows = read_malaga_imu(ext.imu_file)
    assert len(msgs["/imu/data"]) == len(rows.t_ns)
    assert len(msgs["/camera/image_raw"]) == len(ext.left)
    assert msgs["/imu/data"][0][0] == t0 and msgs["/camera/image_raw"][0][0] == t0
