"""
Write a simulated sequence as an EuRoC/ASL folder.

Layout: ``mav0/cam0/data/<t_ns>.png``, ``cam0/data.csv``, ``cam0/sensor.yaml``,
``imu0/data.csv``, ``imu0/sensor.yaml``, ``state_groundtruth_estimate0/data.csv``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.io.formats import (
    CameraConfig,
    ImuData,
    atomic_write,
    write_camera_yaml,
    write_euroc_imu,
    write_imu_yaml,
)
from vio_ros.core.io.image_writer import ImageWriter
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory


def write_euroc_folder(out: Path, *, imu: ImuData, noise: ImuNoise, truth: Trajectory,
                       camera: CameraConfig, frames: Iterable[int],
                       render_frame: Callable[[int], NDArray[np.uint8]],
                       progress: Callable[[int], None] | None = None) -> Path:
    """
    Write ``out/mav0`` from an IMU, the body truth and a renderer called per frame stamp.

    The PNGs are encoded and written on a thread of their own (OpenCV releases the interpreter
    lock), so the next frame renders meanwhile; a write that fails raises ``OSError`` naming
    the file.
    """
    mav = out / "mav0"
    cam_dir = mav / "cam0" / "data"
    cam_dir.mkdir(parents=True, exist_ok=True)
    stamps = []
    with ImageWriter() as writer:
        for t in frames:
            img = render_frame(int(t))
            writer.put(cam_dir / f"{int(t)}.png", img)
            stamps.append(int(t))
            if progress is not None:
                progress(1)
    with atomic_write(mav / "cam0" / "data.csv") as fh:
        fh.write("#timestamp [ns],filename\n")
        for t in stamps:
            fh.write(f"{t},{t}.png\n")
    write_camera_yaml(mav / "cam0" / "sensor.yaml", camera, "vio_ros renderer")
    (mav / "imu0").mkdir(parents=True, exist_ok=True)
    write_euroc_imu(mav / "imu0" / "data.csv", imu)
    write_imu_yaml(mav / "imu0" / "sensor.yaml", noise, "vio_ros simulated IMU")
    gt = mav / "state_groundtruth_estimate0"
    gt.mkdir(parents=True, exist_ok=True)
    v = np.gradient(truth.p, truth.t_ns * 1e-9, axis=0)
    with atomic_write(gt / "data.csv") as fh:
        fh.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                 "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], "
                 "v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
                 "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                 "b_a_RS_S_z [m s^-2]\n")
        for i, t in enumerate(truth.t_ns.tolist()):
            p, q = truth.p[i], truth.q[i]
            vals = [*p, *q, *v[i], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            fh.write(f"{t}," + ",".join(f"{x:.9f}" for x in vals) + "\n")
    return mav
