"""vio_simulate writes a complete EuRoC/ASL folder that the project's readers load back."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vio_ros.core.io.formats import (
    read_camera_yaml,
    read_euroc_groundtruth,
    read_euroc_imu,
    read_imu_yaml,
)
from vio_ros.tools import vio_simulate


def test_builtin_drive_to_euroc_folder(tmp_path: Path) -> None:
    assert vio_simulate.main(["--duration", "4", "--rate", "5", "--out", str(tmp_path)]) == 0
    mav = tmp_path / "mav0"
    imu = read_euroc_imu(mav / "imu0" / "data.csv")
    gt = read_euroc_groundtruth(mav / "state_groundtruth_estimate0" / "data.csv")
    cam = read_camera_yaml(mav / "cam0" / "sensor.yaml")
    noise = read_imu_yaml(mav / "imu0" / "sensor.yaml")
    assert noise.rate_hz == 200.0 and len(imu) == len(gt)
    assert abs((imu.t_ns[-1] - imu.t_ns[0]) * 1e-9 - 4.0) < 0.02
    assert cam.resolution == (800, 600) and abs(cam.intrinsics[0] - 621.18428) < 1e-6
    np.testing.assert_allclose(cam.T_BS[:3, :3] @ [0, 0, 1.0], [1.0, 0, 0], atol=1e-12)
    rows = (mav / "cam0" / "data.csv").read_text().splitlines()[1:]
    assert 15 <= len(rows) <= 20
    t0, name = rows[0].split(",")
    assert name == f"{t0}.png" and gt.t_ns[0] <= int(t0) <= gt.t_ns[-1]
    img = cv2.imread(str(mav / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (600, 800) and (img > 0).mean() > 0.6


def test_bad_arguments_are_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "vio_ros.tools.vio_simulate", "--rate", "0",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "must be > 0" in res.stderr and "Traceback" not in res.stderr
