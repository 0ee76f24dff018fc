"""
The shared real recordings as fusion inputs (used by the real-data tests, bench and sweeps).

The folder comes from one setting: env ``VIO_DATA_DIR`` (default ``../shared/data``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from vio_ros.core.evaluation.fusion import FusionInputs
from vio_ros.core.io.formats import (
    CameraConfig,
    read_camera_yaml,
    read_euroc_groundtruth,
    read_euroc_imu,
    read_imu_yaml,
    read_kitti,
    read_tum,
)
from vio_ros.core.sim.imu_synth import SynthOptions, kitti_to_body, synthesize_imu

_SOURCE = Path(__file__).resolve().parents[2]  # the repository, when run from a checkout
REPO = _SOURCE if (_SOURCE / "config").is_dir() else Path.cwd()
_CONFIG = REPO / "config" if (REPO / "config").is_dir() else \
    Path(sys.prefix) / "share" / "vio_ros" / "config"  # installed by setup.py
XSENS_YAML = _CONFIG / "xsens_mti.yaml"


def data_dir() -> Path:
    """$VIO_DATA_DIR, default ../shared/data (relative to the project root)."""
    return Path(os.environ.get("VIO_DATA_DIR", str(REPO / ".." / "shared" / "data")))


def euroc_v102(root: Path | None = None) -> FusionInputs:
    """Real IMU, the real estimator's body poses as VO (identity extrinsics), Vicon truth."""
    e = (root or data_dir()) / "euroc_v102"
    return FusionInputs(read_euroc_imu(e / "imu0.csv"), read_tum(e / "estimate.tum", "last"),
                        read_camera_yaml(e / "imu_sensor.yaml"),
                        read_imu_yaml(e / "imu_sensor.yaml"),
                        read_euroc_groundtruth(e / "groundtruth.csv"),
                        str(e / "imu0.csv"), str(e / "estimate.tum"))


def kitti00(root: Path | None = None, seed: int = 0) -> FusionInputs:
    """S-PTAM as VO; IMU synthesised from the truth with Xsens-class noise (100 Hz)."""
    k = (root or data_dir()) / "kitti00"
    noise = read_imu_yaml(XSENS_YAML)
    body, T_BS = kitti_to_body(read_kitti(k / "poses_gt.txt", k / "times.txt"), np.zeros(3))
    imu, truth = synthesize_imu(body, noise, SynthOptions(
        rate_hz=100.0, seed=seed, initial_accel_bias=0.05, initial_gyro_bias=0.002))
    return FusionInputs(imu, read_kitti(k / "sptam.txt", k / "times.txt"),
                        CameraConfig(T_BS=T_BS), noise, truth, "synthesised IMU",
                        str(k / "sptam.txt"))
