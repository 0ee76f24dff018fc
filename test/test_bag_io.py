"""rosbag2 input: a damaged bag is read around, and what it lost is reported, never a traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from vio_ros.core.io.bag import read_bag_dataset
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.options import ImuNoise

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
IMU_HZ, CAM_HZ = 200, 20


def _header(t_ns: int) -> Any:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                    frame_id="f")


def _imu(t_ns: int) -> Any:
    v3 = T["geometry_msgs/msg/Vector3"]
    return T["sensor_msgs/msg/Imu"](
        header=_header(t_ns), orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
        orientation_covariance=np.zeros(9), angular_velocity=v3(x=0.0, y=0.0, z=0.01),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=v3(x=0.0, y=0.0, z=9.81),
        linear_acceleration_covariance=np.zeros(9))


def _image(t_ns: int) -> Any:
    w, h = 64, 48
    data = np.random.default_rng(t_ns % 1000).integers(0, 255, w * h).astype(np.uint8)
    return T["sensor_msgs/msg/Image"](header=_header(t_ns), height=h, width=w, encoding="mono8",
                                      is_bigendian=0, step=w, data=data)


def write_bag(root: Path, seconds: float, garbage: dict[str, list[int]],
              wild_imu: tuple[int, ...] = ()) -> None:
    """
    Write IMU at 200 Hz and 64x48 mono8 frames at 20 Hz for ``seconds``.

    ``garbage``: topic -> indices of the messages written as bytes that do not decode;
    ``wild_imu``: indices of IMU messages with a rate no IMU measures (1e300 rad/s).
    """
    t0 = 1_000_000_000
    with Writer(root, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        streams = [("/imu/data", "sensor_msgs/msg/Imu", IMU_HZ, _imu),
                   ("/camera/image_raw", "sensor_msgs/msg/Image", CAM_HZ, _image)]
        for topic, typ, rate, make in streams:
            conn = w.add_connection(topic, typ, typestore=TS)
            for k in range(int(seconds * rate)):
                t = t0 + k * 1_000_000_000 // rate
                msg = make(t)
                if topic == "/imu/data" and k in wild_imu:
                    msg.angular_velocity.z = 1e300
                raw = b"\x00\x01\x00\x00\xff\xff\xff\x7f" if k in garbage.get(topic, []) \
                    else TS.serialize_cdr(msg, typ)
                w.write(conn, t, raw)


@pytest.fixture
def camera() -> CameraConfig:
    return CameraConfig(intrinsics=np.array([50.0, 50.0, 32.0, 24.0]), resolution=(64, 48))


def test_a_whole_bag_reports_nothing_unreadable(tmp_path: Path, camera: CameraConfig) -> None:
    write_bag(tmp_path / "bag", 1.0, {})
    ds = read_bag_dataset(tmp_path / "bag", camera, ImuNoise())
    assert ds.unreadable == {} and len(ds.imu.t_ns) == IMU_HZ and len(ds.frame_ns) == CAM_HZ
    assert sum(1 for _ in ds.images()) == CAM_HZ


def test_a_frame_of_another_size_is_named_by_topic_and_stamp(tmp_path: Path) -> None:
    """The bag's frames are 64x48; a camera of 640x480 makes the first one an error naming it."""
    write_bag(tmp_path / "bag", 0.5, {})
    big = CameraConfig(intrinsics=np.array([500.0, 500.0, 320.0, 240.0]), resolution=(640, 480))
    ds = read_bag_dataset(tmp_path / "bag", big, ImuNoise())
    msg = r"/camera/image_raw at 1000000000 ns: size 64x48 differs from the camera's 640x480"
    with pytest.raises(DataError, match=msg):
        next(iter(ds.images()))


def test_messages_that_do_not_decode_are_skipped_and_counted(
        tmp_path: Path, camera: CameraConfig) -> None:
    write_bag(tmp_path / "bag", 1.0, {"/camera/image_raw": [3, 4], "/imu/data": [10]})
    ds = read_bag_dataset(tmp_path / "bag", camera, ImuNoise())
    assert ds.unreadable == {"/camera/image_raw": 2, "/imu/data": 1}
    assert len(ds.frame_ns) == CAM_HZ - 2 and len(ds.imu.t_ns) == IMU_HZ - 1
    assert sum(1 for _ in ds.images()) == CAM_HZ - 2  # the frames iterator skips them too
    assert ds.window(0.2, None).unreadable == ds.unreadable


def test_vio_run_warns_of_a_damaged_bag_and_records_it(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", 3.0, {"/camera/image_raw": [7]}, wild_imu=(5, 9))
    cfg = tmp_path / "cam.yaml"
    cfg.write_text("vio_node:\n  ros__parameters:\n    camera:\n"
                   "      intrinsics: [50.0, 50.0, 32.0, 24.0]\n      resolution: [64, 48]\n")
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "vio_ros.tools.vio_run", "--dataset",
                          str(tmp_path / "bag"), "--config", str(cfg), "--out", str(out),
                          "--quiet", "--no-plots"], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in res.stderr
    assert "/camera/image_raw: 1 of the messages metadata.yaml lists could not be read" \
        in res.stderr
    assert "2 IMU messages left out (a value not finite or beyond an IMU's range" in res.stderr
    m = json.loads((out / "metrics.json").read_text())  # a still camera: the filter waits
    assert m["bag_unreadable_messages"] == {"/camera/image_raw": 1}
    assert m["bag_imu_dropped"] == 2


def test_a_bag_rosbags_cannot_open_is_one_error_naming_it(
        tmp_path: Path, camera: CameraConfig) -> None:
    write_bag(tmp_path / "bag", 0.5, {})
    (tmp_path / "bag" / "metadata.yaml").write_text("garbage\n")
    with pytest.raises(DataError, match="cannot open the bag"):
        read_bag_dataset(tmp_path / "bag", camera, ImuNoise())
    write_bag(tmp_path / "bag2", 0.5, {})
    mcap = next((tmp_path / "bag2").glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])  # cut short
    with pytest.raises(DataError, match="cannot open the bag"):
        read_bag_dataset(tmp_path / "bag2", camera, ImuNoise())


def test_vio_replay_warns_of_a_damaged_bag(tmp_path: Path) -> None:
    """
    Messages metadata.yaml lists but the file lacks are reported (a damaged or cut file).

    The replayer forwards raw CDR without decoding it, so bytes that do not decode go out as
    they are (rmw drops them at the subscriber, the node runs on); what it cannot see is what
    rosbags could not read, which this test stands in for by listing 3 more than were written.
    """
    import os

    write_bag(tmp_path / "bag", 1.0, {})
    meta = tmp_path / "bag" / "metadata.yaml"
    text = meta.read_text()
    assert text.count("- message_count: 200\n") == 1
    meta.write_text(text.replace("- message_count: 200\n", "- message_count: 203\n"))
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    res = subprocess.run([sys.executable, "-m", "vio_ros.ros.replay", str(tmp_path / "bag"),
                          "--rate", "20"], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "/imu/data: 3 of the 203 messages metadata.yaml lists could not be read" in res.stderr
    assert "/camera/image_raw" not in res.stderr  # whole
    assert "Traceback" not in res.stderr


def _camera_info(fx: float) -> Any:
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(0), height=48, width=64, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.array([fx, 0, 32, 0, fx, 24, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).ravel(), p=np.zeros(12), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))


def _odometry(t_ns: int, x: float, q: tuple[float, float, float, float]) -> Any:
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](w=q[0], x=q[1], y=q[2], z=q[3]))
    v3 = T["geometry_msgs/msg/Vector3"]
    return T["nav_msgs/msg/Odometry"](
        header=_header(t_ns), child_frame_id="b",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=v3(x=0, y=0, z=0), angular=v3(x=0, y=0, z=0)),
            covariance=np.zeros(36)))


def test_what_the_pipeline_would_reject_is_left_out_of_a_bag_dataset(
        tmp_path: Path, camera: CameraConfig) -> None:
    """
    Unusable IMU samples (counted), frames and truth going back: left out.

    IMU samples are unusable when not finite, beyond an IMU's range or not advancing.

    The first camera_info is the one used; a truth pose with a zero quaternion gets identity.
    """
    ms = 1_000_000
    imu_t = [1000 * ms + k * 5 * ms for k in range(20)]
    imu_t[7] = imu_t[6]  # a repeated stamp
    frame_t = [1000 * ms, 1050 * ms, 1040 * ms, 1100 * ms]  # the third goes back
    root = tmp_path / "bag"
    with Writer(root, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_imu = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=TS)
        for k, t in enumerate(imu_t):
            msg = _imu(t)
            if k == 3:
                msg.linear_acceleration.x = float("nan")
            if k == 11:  # finite, but no IMU measures it
                msg.angular_velocity.y = 1e300
            w.write(c_imu, t, TS.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
        c_img = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=TS)
        for k, t in enumerate(frame_t):  # logged in order, the header stamps as given
            w.write(c_img, 1000 * ms + k, TS.serialize_cdr(_image(t), "sensor_msgs/msg/Image"))
        c_info = w.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo",
                                  typestore=TS)
        for k, fx in enumerate((70.0, 90.0)):
            raw = TS.serialize_cdr(_camera_info(fx), "sensor_msgs/msg/CameraInfo")
            w.write(c_info, 1000 * ms + k, raw)
        c_gt = w.add_connection("/ground_truth/odometry", "nav_msgs/msg/Odometry", typestore=TS)
        for k, (t, x, q) in enumerate(((1000 * ms, 0.0, (1.0, 0, 0, 0)),
                                       (1050 * ms, 1.0, (0.0, 0, 0, 0)),
                                       (1020 * ms, 9.0, (1.0, 0, 0, 0)),
                                       (1100 * ms, 2.0, (0.0, 0, 0, 2.0)))):
            w.write(c_gt, 1000 * ms + k, TS.serialize_cdr(_odometry(t, x, q),
                                                          "nav_msgs/msg/Odometry"))
    ds = read_bag_dataset(root, camera, ImuNoise())
    assert len(ds.imu.t_ns) == 17 and np.all(np.diff(ds.imu.t_ns) > 0)
    assert np.all(np.isfinite(ds.imu.a)) and np.max(np.abs(ds.imu.w)) < 100.0
    assert ds.imu_dropped == 3 and ds.window(0.0, None).imu_dropped == 3
    assert ds.frame_ns == [1000 * ms, 1050 * ms, 1100 * ms]
    assert ds.camera.intrinsics[0] == 70.0
    assert ds.gt is not None
    np.testing.assert_array_equal(ds.gt.t_ns, [1000 * ms, 1050 * ms, 1100 * ms])
    np.testing.assert_allclose(ds.gt.p[:, 0], [0.0, 1.0, 2.0])
    np.testing.assert_allclose(ds.gt.q, [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


def test_a_bag_with_too_little_data_is_one_error(tmp_path: Path, camera: CameraConfig) -> None:
    write_bag(tmp_path / "bag", 0.05, {})  # 10 IMU samples, 1 frame
    with pytest.raises(DataError, match="too little data: 10 IMU samples on /imu/data, 1 frames"):
        read_bag_dataset(tmp_path / "bag", camera, ImuNoise())
    write_bag(tmp_path / "bag2", 0.1, {})  # 20 samples, 2 frames: enough
    assert len(read_bag_dataset(tmp_path / "bag2", camera, ImuNoise()).frame_ns) == 2
