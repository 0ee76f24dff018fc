"""The VO's drift rates against the truth (evaluation.vo.drift_rates), on simulated VOs."""

from __future__ import annotations

import numpy as np
import pytest

from vio_ros.core.evaluation.vo import drift_rates
from vio_ros.core.geometry import rot_to_quat, so3_exp
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.options import FilterOptions
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools.common import drift_note

RATE_HZ = 10.0
# a forward camera (optical z = body x), as config/malaga.yaml
T_BS = np.array([[0.0, 0.0, 1.0, 0.1], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5],
                 [0.0, 0.0, 0.0, 1.0]])


def _drive(duration_s: float = 400.0) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """Body truth of a 10 m/s drive that weaves and turns; camera poses R_WC (N,3,3), p_WC."""
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    yaw = 0.3 * np.sin(2 * np.pi * t / 60.0) + 0.004 * t
    p = np.cumsum(10.0 / RATE_HZ * np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], 1), axis=0)
    R_WB = np.array([so3_exp(np.array([0.0, 0.0, a])) for a in yaw])
    gt = Trajectory((t * 1e9).astype(np.int64), p, np.array([rot_to_quat(R) for R in R_WB]))
    R_WC = R_WB @ T_BS[:3, :3]
    p_WC = p + np.einsum("nij,j->ni", R_WB, T_BS[:3, 3])
    return gt, R_WC, p_WC


def _vo(R_WC: np.ndarray, p_WC: np.ndarray, tilt_rate: float, unit_rate: float,
        seed: int, white_rad: float = 0.0) -> Trajectory:
    """Make a VO whose frame tilts (random walk about the horizontal axes) and unit walks."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    n = len(p_WC)
    tilt = np.cumsum(rng.normal(0.0, tilt_rate * np.sqrt(dt), (n, 2)), axis=0)
    log_unit = np.cumsum(rng.normal(0.0, unit_rate * np.sqrt(dt), n))
    R_tilt = np.array([so3_exp(np.array([a, b, 0.0])) for a, b in tilt])
    steps = np.einsum("nij,nj->ni", R_tilt[:-1], np.diff(p_WC, axis=0))
    steps *= 2.5 * np.exp(log_unit[:-1])[:, None]  # 2.5 VO units per metre
    p_V = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    jitter = rng.normal(0.0, white_rad, (n, 3))  # white orientation noise per pose
    q = np.array([rot_to_quat(Rt @ R @ so3_exp(j)) for Rt, R, j in zip(R_tilt, R_WC, jitter)])
    return Trajectory((np.arange(n) * dt * 1e9).astype(np.int64), p_V, q)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_tilting_vo_frame_and_a_walking_unit_are_measured(seed: int) -> None:
    """The VO's tilt and unit random-walk rates come back within 30 % of the simulated ones."""
    gt, R_WC, p_WC = _drive()
    cam = CameraConfig(T_BS=T_BS)
    got = drift_rates(_vo(R_WC, p_WC, 3e-3, 4e-3, seed), gt, cam)
    assert got["vo_tilt_random_walk"] == pytest.approx(3e-3, rel=0.3)
    assert got["vo_unit_random_walk"] == pytest.approx(4e-3, rel=0.3)
    assert got["unit_lag_s"] == 20.0
    # each rate is read from its own error: a tilt alone leaves the unit's rate near zero
    tilt_only = drift_rates(_vo(R_WC, p_WC, 3e-3, 0.0, seed), gt, cam)
    assert tilt_only["vo_tilt_random_walk"] == pytest.approx(3e-3, rel=0.3)
    assert tilt_only["vo_unit_random_walk"] < 1e-3
    # white orientation noise of 0.003 rad per pose is not a drift (read at one lag it would
    # add 1.3e-3), with the drift or without it
    noisy = drift_rates(_vo(R_WC, p_WC, 3e-3, 4e-3, seed, white_rad=3e-3), gt, cam)
    assert noisy["vo_tilt_random_walk"] == pytest.approx(3e-3, rel=0.3)
    still = drift_rates(_vo(R_WC, p_WC, 0.0, 0.0, seed, white_rad=3e-3), gt, cam)
    assert still["vo_tilt_random_walk"] < 3e-4


def test_a_vo_without_drift_has_zero_rates_and_a_short_one_none() -> None:
    """Exact poses (any Sim(3) away) give rates of ~0; too short a map gives None, not a number."""
    gt, R_WC, p_WC = _drive()
    cam = CameraConfig(T_BS=T_BS)
    exact = drift_rates(_vo(R_WC, p_WC, 0.0, 0.0, 0), gt, cam)
    assert exact["vo_tilt_random_walk"] < 1e-6
    assert exact["vo_unit_random_walk"] < 1e-6
    assert exact["vo_tilt_max_deg"] < 1e-3
    gt_short, R_s, p_s = _drive(6.0)
    short = drift_rates(_vo(R_s, p_s, 3e-3, 4e-3, 0), gt_short, cam)
    assert short["vo_tilt_random_walk"] is None  # under twice the 10 s lag
    assert short["vo_unit_random_walk"] is None  # 1.5 s windows: a lag under 2 s


def test_the_tools_say_when_the_vo_drifts_faster_than_the_filter_assumes() -> None:
    """vio_run / vio_fuse print one line naming each rate above 2x its filter option."""
    o = FilterOptions()  # tilt 1e-4 rad/sqrt(s), unit 2e-3 /sqrt(s)
    tilt = drift_note("vio_run", {"vo_tilt_random_walk": 3e-3, "vo_unit_random_walk": 3e-3}, o)
    assert tilt is not None and tilt.startswith("vio_run: the VO drifts faster")
    assert "its frame tilts 3.00e-03 rad/sqrt(s) (filter.vision_rollpitch_random_walk 1.00e-04)" \
        in tilt and "unit" not in tilt  # 3e-3 is under 2x the unit's 2e-3
    both = drift_note("vio_fuse", {"vo_tilt_random_walk": 3e-3, "vo_unit_random_walk": 5e-3}, o)
    assert both is not None and "its unit walks 5.00e-03 /sqrt(s) (filter.scale_random_walk" in both
    assert drift_note("vio_run", {"vo_tilt_random_walk": 1.5e-4, "vo_unit_random_walk": None},
                      o) is None
    assert drift_note("vio_run", {}, o) is None
