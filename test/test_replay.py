"""
Test vio_replay against an in-process subscriber.

Message counts and timing of a generated bag, /clock, topic selection, bad input.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, Imu

from vio_ros.core.options import ImuNoise
from vio_ros.core.sim.imu_synth import SynthOptions, builtin_drive, synthesize_imu
from vio_ros.core.sim.malaga_writer import write_malaga_extract
from vio_ros.tools import malaga_to_bag

DOMAIN = str(70 + os.getpid() % 30)
ENV = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=DOMAIN)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("replay")
    body = builtin_drive(6.0, 100.0, seed=3)
    imu, truth = synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=100.0))
    root = write_malaga_extract(d, "malaga-replay-extract", truth, imu, image_rate_hz=5.0,
                                stereo=False)
    out = d / "bag"
    assert malaga_to_bag.main([str(root), "-o", str(out)]) == 0
    return out


@pytest.fixture
def listener() -> Iterator[tuple[Node, SingleThreadedExecutor, dict[str, list[float]]]]:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(DOMAIN))
    node = Node("replay_listener", context=ctx)
    got: dict[str, list[float]] = {"imu": [], "image": [], "clock": []}
    qos = QoSProfile(depth=1000)
    node.create_subscription(Imu, "/imu/data", lambda m: got["imu"].append(time.monotonic()),
                             qos)
    node.create_subscription(Image, "/camera/image_raw",
                             lambda m: got["image"].append(time.monotonic()), qos)

    def on_clock(m: Clock) -> None:
        got["clock"].append(m.clock.sec + m.clock.nanosec * 1e-9)

    node.create_subscription(Clock, "/clock", on_clock, qos)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    yield node, ex, got
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def run_replay(ex: SingleThreadedExecutor, args: list[str]) -> subprocess.CompletedProcess[str]:
    proc = subprocess.Popen([sys.executable, "-m", "vio_ros.ros.replay", *args], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.002)
    end = time.monotonic() + 1.0  # drain what is in flight
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)
    out, err = proc.communicate(timeout=10)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_counts_timing_and_clock(bag: Path, listener) -> None:  # type: ignore[no-untyped-def]
    _, ex, got = listener
    res = run_replay(ex, [str(bag), "--rate", "2", "--clock", "--wait-for-subscribers"])
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    n_imu = int(res.stdout.split("/imu/data ")[1].split(",")[0])
    assert len(got["imu"]) == n_imu and n_imu > 500
    assert len(got["image"]) == int(res.stdout.split("/camera/image_raw ")[1].split(",")[0])
    span = got["imu"][-1] - got["imu"][0]
    assert span == pytest.approx(6.0 / 2, rel=0.15)  # bag time / rate
    dt = np.diff(got["imu"])
    assert np.median(dt) == pytest.approx(0.01 / 2, rel=0.5)
    assert len(got["clock"]) >= n_imu and all(np.diff(got["clock"]) >= 0)


def test_topic_selection_and_start(bag: Path, listener) -> None:  # type: ignore[no-untyped-def]
    _, ex, got = listener
    res = run_replay(ex, [str(bag), "--rate", "4", "--topics", "/imu/data", "--start", "3",
                          "--wait-for-subscribers"])
    assert res.returncode == 0, res.stderr
    assert got["image"] == [] and 250 < len(got["imu"]) < 350


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "vio_ros.ros.replay", str(tmp_path)], env=ENV,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "not a rosbag2 directory" in res.stderr
    assert "Traceback" not in res.stderr


def test_bad_ros_arguments_are_one_line(bag: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "vio_ros.ros.replay", str(bag), "--ros-args",
                          "--no-such-flag"], env=ENV, capture_output=True, text=True, timeout=30)
    assert res.returncode == 2, res.stderr
    assert "vio_replay: error: unknown ROS arguments ['--no-such-flag']" in res.stderr
    assert "Traceback" not in res.stderr
