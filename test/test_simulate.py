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


def test_a_drive_beyond_the_memory_is_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "sim"  # 1e9 s at 100 Hz: numpy refuses the 745 GiB at once
    res = subprocess.run([sys.executable, "-m", "vio_ros.tools.vio_simulate", "--duration", "1e9",
                          "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and "error: out of memory: Unable to allocate" in res.stderr
    assert "Traceback" not in res.stderr and not out.exists()


def test_shuttle_drive_is_periodic_and_smooth() -> None:
    from vio_ros.core.sim.imu_synth import shuttle_drive, shuttle_road

    rate = 200.0
    b = shuttle_drive(130.0, rate, lap_s=60.0, distance_m=120.0, standstill_s=4.0)
    n = int(60 * rate)
    np.testing.assert_allclose(b.p[n:2 * n], b.p[:n], atol=1e-9)  # the same pose every lap
    np.testing.assert_allclose(b.q[n:2 * n], b.q[:n], atol=1e-12)
    x = b.p[:, 0]
    t = (b.t_ns - b.t_ns[0]) * 1e-9
    assert np.all(x[t < 4.0] == 0.0) and abs(x[int(32 * rate)] - 120.0) < 1e-9
    assert abs(x[int(62 * rate)]) < 1e-9  # back at the start, in reverse
    v = np.gradient(x, 1.0 / rate)
    a = np.gradient(v, 1.0 / rate)
    assert abs(v.max() - 2 * 120.0 / 26.0) < 0.01 and abs(v.min() + 2 * 120.0 / 26.0) < 0.01
    assert np.abs(a).max() < 2 * np.pi * 120.0 / 26.0**2 * 1.01  # no jumps in acceleration
    assert np.abs(np.diff(a[2:-2])).max() < 0.01
    road = shuttle_road(60.0, 120.0, 4.0)
    assert road.p[0, 0] == 0.0 and road.p[-1, 0] > 199.0
    assert np.all(np.diff(road.p[:, 0]) >= 0.0)  # driven once, forward


def test_shuttle_motion_renders(tmp_path: Path) -> None:
    assert vio_simulate.main(["--motion", "shuttle", "--duration", "12", "--rate", "2",
                              "--camera", "vga", "--speed", "8", "--out", str(tmp_path)]) == 0
    mav = tmp_path / "mav0"
    gt = read_euroc_groundtruth(mav / "state_groundtruth_estimate0" / "data.csv")
    d = 8.0 * (30.0 - 2.0) / 2.0  # top speed 8 m/s: 112 m one way
    t = (gt.t_ns - gt.t_ns[0]) * 1e-9
    assert np.all(np.abs(gt.p[t < 1.9, 0]) < 1e-6) and 0.1 * d < gt.p[-1, 0] < 0.5 * d
    rows = (mav / "cam0" / "data.csv").read_text().splitlines()[1:]
    img = cv2.imread(str(mav / "cam0" / "data" / rows[-1].split(",")[1]), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (480, 640) and img.std() > 10.0
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "vio_ros.tools.vio_simulate", "--motion",
                          "shuttle", "--standstill", "29.5", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--standstill" in res.stderr and "Traceback" not in res.stderr


def test_a_png_that_cannot_be_written_is_named(tmp_path: Path) -> None:
    """The PNGs go out on a writer thread; its failure comes back as OSError with the file."""
    import pytest

    from vio_ros.core.options import ImuNoise
    from vio_ros.core.sim.euroc_writer import write_euroc_folder
    from vio_ros.core.sim.imu_synth import SynthOptions, builtin_drive, synthesize_imu

    noise = ImuNoise()
    imu, truth = synthesize_imu(builtin_drive(2.0, 200.0), noise, SynthOptions(rate_hz=200.0))
    camera = vio_simulate.default_camera(20.0)
    stamps = [int(truth.t_ns[0]) + k * 50_000_000 for k in range(1, 30)]
    grey = np.full((60, 80), 128, dtype=np.uint8)
    ok = write_euroc_folder(tmp_path / "ok", imu=imu, noise=noise, truth=truth, camera=camera,
                            frames=stamps, render_frame=lambda t: grey + np.uint8(t % 7))
    for t in stamps:  # every frame written, each its own image
        img = cv2.imread(str(ok / "cam0" / "data" / f"{t}.png"), cv2.IMREAD_GRAYSCALE)
        assert img is not None and int(img[0, 0]) == 128 + t % 7
    bad = tmp_path / "bad" / "mav0" / "cam0" / "data" / f"{stamps[3]}.png"
    bad.mkdir(parents=True)  # a directory where the PNG should go
    with pytest.raises(OSError, match=f"cannot write .*{stamps[3]}.png"):
        write_euroc_folder(tmp_path / "bad", imu=imu, noise=noise, truth=truth, camera=camera,
                           frames=stamps, render_frame=lambda t: grey)
    from vio_ros.core.io.image_writer import ImageWriter

    # cv2 raises here instead of returning False: the writer must not die and leave put() blocked
    with pytest.raises(OSError, match=r"cannot write .*frame\.xyz"), \
            ImageWriter(depth=1) as writer:
        for _ in range(5):
            writer.put(tmp_path / "frame.xyz", grey)
