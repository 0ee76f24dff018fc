"""The core never imports ROS (checked in a fresh interpreter)."""

from __future__ import annotations

import subprocess
import sys


def test_core_imports_without_rclpy() -> None:
    code = ("import sys, vio_ros.core.pipeline, vio_ros.core.evaluation.fusion, "
            "vio_ros.core.io.formats, vio_ros.core.sim.imu_synth, vio_ros.core.evaluation.sweep;"
            "bad=[m for m in sys.modules if m.split('.')[0] in "
            "('rclpy','sensor_msgs','nav_msgs','geometry_msgs')];"
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
