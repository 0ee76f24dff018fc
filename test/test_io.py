"""Readers and writers: round trips and every error case names the file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio_ros.core.geometry import quat_normalize
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import (
    CameraConfig,
    ImuData,
    atomic_write,
    load_yaml,
    read_camera_yaml,
    read_euroc_groundtruth,
    read_euroc_imu,
    read_imu_yaml,
    read_kitti,
    read_tum,
    write_camera_yaml,
    write_euroc_imu,
    write_imu_yaml,
    write_tum,
)
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory

RNG = np.random.default_rng(3)


def traj(n: int = 20) -> Trajectory:
    t = 1_403_715_523_000_000_000 + np.arange(n, dtype=np.int64) * 50_000_001
    q = np.array([quat_normalize(RNG.normal(size=4)) for _ in range(n)])
    return Trajectory(t, RNG.normal(size=(n, 3)), q)


def test_tum_round_trip_keeps_nanoseconds(tmp_path: Path) -> None:
    a = traj()
    write_tum(tmp_path / "a.tum", a)
    b = read_tum(tmp_path / "a.tum")
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_allclose(a.p, b.p, atol=1e-9)
    np.testing.assert_allclose(a.q, b.q, atol=1e-8)


def test_euroc_imu_round_trip(tmp_path: Path) -> None:
    imu = ImuData(np.arange(10, dtype=np.int64) * 5_000_000 + 7, RNG.normal(size=(10, 3)),
                  RNG.normal(size=(10, 3)))
    write_euroc_imu(tmp_path / "imu.csv", imu)
    back = read_euroc_imu(tmp_path / "imu.csv")
    np.testing.assert_array_equal(back.t_ns, imu.t_ns)
    np.testing.assert_allclose(back.w, imu.w, rtol=1e-11)


def test_yaml_round_trips(tmp_path: Path) -> None:
    noise = ImuNoise(1e-3, 2e-4, 3e-3, 4e-5, 100.0)
    write_imu_yaml(tmp_path / "imu.yaml", noise)
    assert read_imu_yaml(tmp_path / "imu.yaml") == noise
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    cam = CameraConfig(T_BS=T, intrinsics=np.array([500.0, 501.0, 320.0, 240.0]))
    write_camera_yaml(tmp_path / "cam.yaml", cam)
    back = read_camera_yaml(tmp_path / "cam.yaml")
    np.testing.assert_allclose(back.T_BS, T)
    np.testing.assert_allclose(back.intrinsics, cam.intrinsics)


def test_kitti_reader_pairs_poses_and_times(tmp_path: Path) -> None:
    (tmp_path / "p.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 2 0 0 1 3\n")
    (tmp_path / "t.txt").write_text("0.0\n0.1\n")
    k = read_kitti(tmp_path / "p.txt", tmp_path / "t.txt")
    np.testing.assert_allclose(k.p[1], [1, 2, 3])
    assert k.t_ns[1] == 100_000_000


BAD_TUM = {
    "columns": ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", 2, "expected 8 values"),
    "number": ("1.0 0 0 0 0 0 0 1\n2.0 0 x 0 0 0 0 1\n", 2, "not a number"),
    "nan": ("1.0 0 0 0 0 0 0 1\n2.0 0 nan 0 0 0 0 1\n", 2, "NaN"),
    "back": ("# c\n2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", 3, "does not increase"),
    "duplicate": ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", 2, "does not increase"),
    "quaternion": ("1.0 0 0 0 0 0 0 2\n", 1, "norm"),
}


@pytest.mark.parametrize("case", list(BAD_TUM))
def test_tum_errors_name_file_and_line(tmp_path: Path, case: str) -> None:
    text, line, what = BAD_TUM[case]
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(DataError) as err:
        read_tum(path)
    assert err.value.line == line
    assert str(err.value).startswith(f"{path}:{line}:")
    assert what in str(err.value)


def test_tum_duplicates_can_keep_the_last(tmp_path: Path) -> None:
    path = tmp_path / "dup.tum"
    path.write_text("1.0 0 0 0 0 0 0 1\n1.0 5 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    t = read_tum(path, duplicates="last")
    assert len(t) == 2 and t.p[0, 0] == 5.0


def test_imu_and_groundtruth_errors(tmp_path: Path) -> None:
    p = tmp_path / "imu.csv"
    p.write_text("#h\n100,0,0,0,0,0,9.8\n90,0,0,0,0,0,9.8\n")
    with pytest.raises(DataError, match=r"imu.csv:3: time stamp"):
        read_euroc_imu(p)
    p.write_text("100,0,0,0,0,9.8\n")
    with pytest.raises(DataError, match=r"imu.csv:1: expected 7"):
        read_euroc_imu(p)
    p.write_text("1.5,0,0,0,0,0,9.8\n")
    with pytest.raises(DataError, match=r"integer nanosecond"):
        read_euroc_imu(p)
    # finite, but beyond any IMU's range (integrated, 1e300 rad/s overflowed the attitude step)
    p.write_text("100,0,0,0,0,0,9.8\n105,0,1e300,0,0,0,9.8\n")
    with pytest.raises(DataError, match=r"imu.csv:2: angular rate 1e\+300 rad/s beyond 100"):
        read_euroc_imu(p)
    p.write_text("100,0,0,0,0,0,9.8\n105,0,0,0,0,0,9.8\n110,100.001,0,0,0,0,9.8\n")
    with pytest.raises(DataError, match=r"imu.csv:3: angular rate 100 rad/s beyond 100"):
        read_euroc_imu(p)  # just above the bound
    p.write_text("100,0,0,0,0,0,9.8\n105,0,0,0,0,-5001,9.8\n")
    with pytest.raises(DataError, match=r"imu.csv:2: specific force 5001 m/s\^2 beyond 5000"):
        read_euroc_imu(p)
    p.write_text("100,100,-100,0,5000,0,-5000\n")  # the bounds themselves are accepted
    assert len(read_euroc_imu(p).t_ns) == 1
    g = tmp_path / "gt.csv"
    g.write_text("100,0,0,0,1,0,0\n")
    with pytest.raises(DataError, match=r"gt.csv:1: expected at least 8"):
        read_euroc_groundtruth(g)
    with pytest.raises(DataError, match="file not found"):
        read_euroc_imu(tmp_path / "missing.csv")
    (tmp_path / "empty.csv").write_text("# only a header\n")
    with pytest.raises(DataError, match="no data lines"):
        read_euroc_imu(tmp_path / "empty.csv")


def test_kitti_errors(tmp_path: Path) -> None:
    (tmp_path / "p.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    (tmp_path / "t.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DataError, match=r"p.txt:2: rotation part"):
        read_kitti(tmp_path / "p.txt", tmp_path / "t.txt")
    (tmp_path / "t.txt").write_text("0.0\n")
    with pytest.raises(DataError, match="1 stamps for 2 poses"):
        read_kitti(tmp_path / "p.txt", tmp_path / "t.txt")


def test_a_frame_of_another_size_is_named_by_its_file(tmp_path: Path) -> None:
    """A KITTI folder whose third image is smaller: the error names that file, not 'image'."""
    import cv2

    from vio_ros.core.io.kitti import read_kitti_dataset

    (tmp_path / "image_0").mkdir()
    for k, size in enumerate([(370, 1226), (370, 1226), (100, 100)]):
        cv2.imwrite(str(tmp_path / "image_0" / f"{k:06d}.png"), np.zeros(size, np.uint8))
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n")
    (tmp_path / "calib.txt").write_text("P0: 700 0 613 0 0 700 185 0 0 0 1 0\n")
    ds = read_kitti_dataset(tmp_path)
    assert ds.image(1).shape == (370, 1226)
    msg = r"000002.png: size 100x100 differs from the camera's 1226x370"
    with pytest.raises(DataError, match=msg):
        list(ds.images())


def test_yaml_errors(tmp_path: Path) -> None:
    y = tmp_path / "imu.yaml"
    y.write_text("gyroscope_noise_density: 1e-4\n")
    with pytest.raises(DataError, match="missing 'accelerometer_noise_density'"):
        read_imu_yaml(y)
    y.write_text("accelerometer_noise_density: -1\n")
    with pytest.raises(DataError, match="must be > 0"):
        read_imu_yaml(y)
    y.write_text("a: [1, 2\n")
    with pytest.raises(DataError, match="invalid YAML"):
        read_imu_yaml(y)
    c = tmp_path / "cam.yaml"
    c.write_text("T_BS: {data: [1, 2, 3]}\n")
    with pytest.raises(DataError, match="16 numbers"):
        read_camera_yaml(c)
    c.write_text("T_BS: {data: [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}\n")
    with pytest.raises(DataError, match="not a rotation"):
        read_camera_yaml(c)
    c.write_text("T_BS: {data: [1,0,0,0, 0,1,0,0, 0,0,1,101, 0,0,0,1]}\n")
    with pytest.raises(DataError, match="translation of 101 m is not a camera-IMU lever arm"):
        read_camera_yaml(c)
    c.write_text("T_BS: {data: [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,1,1]}\n")
    with pytest.raises(DataError, match=r"last row is \[0.0, 0.0, 1.0, 1.0\]"):
        read_camera_yaml(c)
    # a key given twice is an error naming its line (PyYAML would keep the last silently)
    c.write_text("time_offset_s: 0.1\n\ntime_offset_s: 0.2\n")
    with pytest.raises(DataError, match=r"cam.yaml:3: invalid YAML: key 'time_offset_s' given "
                                        "twice"):
        read_camera_yaml(c)
    c.write_text("base: &b {a: 1, b: 2}\nx:\n  <<: *b\n  b: 3\n")  # a merge may be overridden
    assert load_yaml(c) == {"base": {"a": 1, "b": 2}, "x": {"a": 1, "b": 3}}
    with pytest.raises(DataError, match=r"cam.yaml:1: invalid YAML: found character '\\t'"):
        c.write_text("\tT_BS: 1\n")
        read_camera_yaml(c)
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(DataError, match=r"bin\.yaml: cannot read"):
        load_yaml(tmp_path / "bin.yaml")
    with pytest.raises(DataError, match="cannot read"):
        load_yaml(tmp_path)  # a directory


def test_atomic_write_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    target.write_text("previous\n")
    with pytest.raises(RuntimeError), atomic_write(target) as fh:
        fh.write("partial")
        raise RuntimeError("interrupted")
    assert target.read_text() == "previous\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_kitti_folder_calib_speed_and_rate(tmp_path: Path) -> None:
    """calib.txt with or without keys (other keys skipped), speed_yawrate.csv, the frame rate."""
    import cv2

    from vio_ros.core.io.kitti import read_kitti_calib, read_kitti_dataset, read_speed_csv

    (tmp_path / "image_0").mkdir()
    for k in range(3):  # upper-case suffixes are images too
        cv2.imwrite(str(tmp_path / "image_0" / f"{k:06d}.PNG"), np.zeros((40, 60), np.uint8))
    (tmp_path / "times.txt").write_text("0.0\n0.05\n0.1\n")
    calib = tmp_path / "calib.txt"
    calib.write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\nP0: 700 0 30 0 0 710 20 0 0 0 1 0\n"
                     "P1: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    np.testing.assert_allclose(read_kitti_calib(calib), [[700, 0, 30], [0, 710, 20], [0, 0, 1]])
    calib.write_text("500 0 30 0 0 500 20 0 0 0 1 0\n")
    assert read_kitti_calib(calib)[0, 0] == 500.0
    ds = read_kitti_dataset(tmp_path)
    assert len(ds.frame_ns) == 3 and ds.camera.rate_hz == pytest.approx(20.0)
    assert ds.camera.resolution == (60, 40) and ds.speed is None
    calib.write_text("P0: 700 0 30 0 0 710 20 0 0 0 2 0\n")
    with pytest.raises(DataError, match=r"calib.txt:1: P0's 3x3 block is not an intrinsic"):
        read_kitti_calib(calib)
    calib.write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match="no P0 projection matrix"):
        read_kitti_calib(calib)
    speed = tmp_path / "speed_yawrate.csv"
    speed.write_text("t_s,speed_mps,yaw_rate_radps\n0.0,5.0,0.0\n0.05,5.5,0.01\n")
    ref = read_speed_csv(speed)
    np.testing.assert_array_equal(ref.t_ns, [0, 50_000_000])
    np.testing.assert_allclose(ref.speed, [5.0, 5.5])
    speed.write_text("t_s,speed_mps,yaw_rate_radps\n0.0,5.0,0.0\n0.0,5.5,0.01\n")
    with pytest.raises(DataError, match=r"speed_yawrate.csv:3: time stamp 0 ns does not increase"):
        read_speed_csv(speed)
    speed.write_text("t_s,speed_mps,yaw_rate_radps\n0.0,-1.0,0.0\n")
    with pytest.raises(DataError, match=r"speed_yawrate.csv:2: speed -1.0 m/s is negative"):
        read_speed_csv(speed)


def test_euroc_frame_list_and_window(tmp_path: Path) -> None:
    """cam0/data.csv's lines need exactly two fields; a window keeps 1 s of IMU before it."""
    from vio_ros.core.io.euroc import EurocDataset, read_frame_list

    csv = tmp_path / "data.csv"
    csv.write_text("#timestamp [ns],filename\n100,a.png\n200,b.png,extra\n")
    with pytest.raises(DataError, match=r"data.csv:3: expected 'timestamp,filename', found 3"):
        read_frame_list(csv)
    csv.write_text("#timestamp [ns],filename\n100,a.png\n200,b.png\n")
    stamps, files = read_frame_list(csv)
    assert stamps == [100, 200]
    assert files == [tmp_path / "data" / "a.png", tmp_path / "data" / "b.png"]
    s = 1_000_000_000
    frames = [10 * s + k * s // 10 for k in range(50)]  # 10 Hz from 10 s to 14.9 s
    t_imu = np.arange(0, 20 * s, s // 100, dtype=np.int64)  # 100 Hz from 0 to 20 s
    imu = ImuData(t_imu, np.zeros((len(t_imu), 3)), np.zeros((len(t_imu), 3)))
    ds = EurocDataset(tmp_path, frames, [tmp_path / f"{k}.png" for k in range(50)],
                      CameraConfig(), imu, ImuNoise(), None)
    w = ds.window(1.0, 2.0)
    assert w.frame_ns[0] == 11 * s and w.frame_ns[-1] == 13 * s and len(w.frame_ns) == 21
    assert w.imu.t_ns[0] == 10 * s and w.imu.t_ns[-1] == 13 * s  # 1 s before the first frame
    with pytest.raises(DataError, match="fewer than 2 frames"):
        ds.window(10.0, 1.0)
