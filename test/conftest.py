"""Shared fixtures: the real-data folder (fails in CI when missing) and small simulations."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from vio_ros.core.evaluation.fusion import FusionInputs
from vio_ros.core.threads import limit_blas_threads
from vio_ros.tools import datasets
from vio_ros.tools.vio_demo import simulated_inputs

REPO = Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    """BLAS on one thread, as in the tools and the node: the same results in every test order."""
    limit_blas_threads()


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """$VIO_DATA_DIR (default ../shared/data); missing data fails under CI=true, else skips."""
    d = datasets.data_dir()
    if not (d / "euroc_v102" / "imu0.csv").exists():
        msg = f"real data not found in {d} (set VIO_DATA_DIR)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return d


def real_folder(data_dir: Path, name: str, marker: str) -> Path:
    """``data_dir / name`` with ``marker`` in it; missing fails under CI=true, else skips."""
    folder = data_dir / name
    if not (folder / marker).exists():
        msg = f"{folder / marker} not found (set VIO_DATA_DIR)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return folder


@pytest.fixture(scope="session")
def sim_drive() -> FusionInputs:
    """Simulate a 40 s drive: noisy IMU with biases, VO at scale 2.5."""
    return simulated_inputs(40.0, 2.5, 3)


@pytest.fixture(scope="session")
def moving_drive(sim_drive: FusionInputs) -> FusionInputs:
    """sim_drive from 3 s on (accelerating at about 4 m/s^2): no standstill at the start."""
    from dataclasses import replace

    from vio_ros.core.io.formats import ImuData

    imu, vo = sim_drive.imu, sim_drive.vo
    k = int(np.searchsorted(imu.t_ns, imu.t_ns[0] + 3_000_000_000))
    j = int(np.searchsorted(vo.t_ns, imu.t_ns[k]))
    return replace(sim_drive, imu=ImuData(imu.t_ns[k:], imu.w[k:], imu.a[k:]),
                   vo=replace(vo, t_ns=vo.t_ns[j:], p=vo.p[j:], q=vo.q[j:]))


@pytest.fixture(scope="session")
def rendered_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Render a 12 s drive (2 s standstill, then motion) to a EuRoC folder (procedural)."""
    from vio_ros.tools import vio_simulate

    out = tmp_path_factory.mktemp("rendered_drive")
    assert vio_simulate.main(["--duration", "12", "--texture", "procedural", "--noise", "1.0",
                              "--seed", "4", "--out", str(out)]) == 0
    return out
