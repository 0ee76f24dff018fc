"""A VO's increment errors against the truth (evaluation.vo.increment_noise), on simulated VOs."""

from __future__ import annotations

import numpy as np
import pytest

from vio_ros.core.evaluation.vo import increment_noise
from vio_ros.core.geometry import rot_to_quat, so3_exp
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.options import FilterOptions
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools.common import increment_note

RATE_HZ = 10.0
LAMBDA = 2.5  # VO units per metre
# a forward camera (optical z = body x), 0.1 m ahead of the IMU and 1.5 m up
T_BS = np.array([[0.0, 0.0, 1.0, 0.1], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5],
                 [0.0, 0.0, 0.0, 1.0]])
CAM = CameraConfig(T_BS=T_BS)


def _drive(n: int, speeds: tuple[float, float] = (2.0, 14.0)
           ) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """Body truth of a weaving drive whose speed sweeps ``speeds`` [m/s]; camera R_WC, p_WC."""
    t = np.arange(n) / RATE_HZ
    v = speeds[0] + (speeds[1] - speeds[0]) * 0.5 * (1.0 - np.cos(2 * np.pi * t / 40.0))
    yaw = 0.6 * np.sin(2 * np.pi * t / 6.0)  # up to 0.06 rad a frame: camera k-1 is not k
    p = np.cumsum((v / RATE_HZ)[:, None] * np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], 1), 0)
    R_WB = np.array([so3_exp(np.array([0.0, 0.0, a])) for a in yaw])
    gt = Trajectory((t * 1e9).astype(np.int64), p, np.array([rot_to_quat(R) for R in R_WB]))
    return gt, R_WB @ T_BS[:3, :3], p + np.einsum("nij,j->ni", R_WB, T_BS[:3, 3])


def _vo(R_WC: np.ndarray, p_WC: np.ndarray, e_p: np.ndarray, e_rot: np.ndarray) -> Trajectory:
    """
    Make a VO (another frame, LAMBDA units per metre) whose increments err by e_p and e_rot.

    ``e_p`` [m], ``e_rot`` [rad] (N - 1, 3): the errors of increment k-1 -> k in camera k-1.
    """
    R_V0 = so3_exp(np.array([0.3, -0.2, 1.0]))  # the VO's frame against the world
    R, p = [R_V0 @ R_WC[0]], [np.array([5.0, -1.0, 2.0])]
    for k in range(1, len(p_WC)):
        d = R_WC[k - 1].T @ (p_WC[k] - p_WC[k - 1])
        rel = R_WC[k - 1].T @ R_WC[k]
        p.append(p[-1] + LAMBDA * R[-1] @ (d + e_p[k - 1]))
        R.append(R[-1] @ so3_exp(e_rot[k - 1]) @ rel)
    return Trajectory((np.arange(len(p_WC)) / RATE_HZ * 1e9).astype(np.int64), np.array(p),
                      np.array([rot_to_quat(x) for x in R]))


@pytest.mark.parametrize("seed", [1, 2])
def test_white_increment_errors_are_measured(seed: int) -> None:
    """A floor plus a share of the step, and a rotation error, come back within 15 %."""
    n = 3000
    gt, R_WC, p_WC = _drive(n)
    rng = np.random.default_rng(seed)
    step = np.linalg.norm(np.diff(p_WC, axis=0), axis=1)
    sigma = np.sqrt(0.01**2 + (0.03 * step) ** 2)  # 1 cm and 3 % of the step, per axis
    e_p = rng.normal(0.0, 1.0, (n - 1, 3)) * sigma[:, None]
    got = increment_noise(_vo(R_WC, p_WC, e_p, np.zeros((n - 1, 3))), gt, CAM)
    assert got["vo_increment_count"] == n - 1
    assert got["vo_increment_split_identifiable"] is True
    assert got["vo_increment_sigma_p_m"] == pytest.approx(0.01, rel=0.15)
    assert got["vo_increment_sigma_rel"] == pytest.approx(0.03, rel=0.15)
    assert got["vo_increment_sigma_total_m"] == pytest.approx(np.sqrt(np.mean(sigma**2)),
                                                              rel=0.05)
    assert got["vo_increment_sigma_theta_rad"] < 1e-9
    assert abs(got["vo_increment_lag1"]) < 0.1
    assert got["vo_increment_sum_ratio"] == pytest.approx(1.0, abs=0.3)
    # rotation errors alone, 2 mrad per axis
    e_rot = rng.normal(0.0, 0.002, (n - 1, 3))
    rot = increment_noise(_vo(R_WC, p_WC, np.zeros((n - 1, 3)), e_rot), gt, CAM)
    assert rot["vo_increment_sigma_theta_rad"] == pytest.approx(0.002, rel=0.05)
    assert rot["vo_increment_sigma_total_m"] < 0.003


def test_correlated_increment_errors_show_in_the_lag_and_the_sums() -> None:
    """AR(1) errors (rho 0.6): lag 1 about 0.6, and ten increments' sum about 3.3x white's."""
    n = 3000
    gt, R_WC, p_WC = _drive(n)
    rng = np.random.default_rng(3)
    rho, e = 0.6, np.zeros((n - 1, 3))
    w = rng.normal(0.0, 0.02 * np.sqrt(1 - rho**2), (n - 1, 3))
    for k in range(1, n - 1):
        e[k] = rho * e[k - 1] + w[k]
    got = increment_noise(_vo(R_WC, p_WC, e, np.zeros((n - 1, 3))), gt, CAM)
    assert got["vo_increment_lag1"] == pytest.approx(rho, abs=0.08)
    ratio = 1.0 + 2.0 * sum((1.0 - k / 10.0) * rho**k for k in range(1, 10))  # 3.32
    assert got["vo_increment_sum_ratio"] == pytest.approx(ratio, rel=0.3)
    assert got["vo_increment_sigma_total_m"] == pytest.approx(0.02, rel=0.15)


def test_one_speed_cannot_split_the_floor_from_the_share_and_gaps_are_left_out() -> None:
    """At one speed all of it is the floor; a dropped pose's increment is not counted."""
    n = 1500
    gt, R_WC, p_WC = _drive(n, speeds=(10.0, 10.0))
    rng = np.random.default_rng(4)
    e_p = rng.normal(0.0, 0.015, (n - 1, 3))
    vo = _vo(R_WC, p_WC, e_p, np.zeros((n - 1, 3)))
    got = increment_noise(vo, gt, CAM)
    assert got["vo_increment_split_identifiable"] is False
    assert got["vo_increment_sigma_rel"] == 0.0
    assert got["vo_increment_sigma_p_m"] == got["vo_increment_sigma_total_m"]
    assert got["vo_increment_sigma_p_m"] == pytest.approx(0.015, rel=0.1)
    keep = np.ones(n, bool)
    keep[700:705] = False  # five poses lost, then the VO jumps: no increment across the gap
    p_jump = vo.p.copy()
    p_jump[705:] += np.array([3.0, -2.0, 1.0])
    holed = increment_noise(Trajectory(vo.t_ns[keep], p_jump[keep], vo.q[keep]), gt, CAM)
    assert holed["vo_increment_count"] == n - 1 - 6
    assert holed["vo_increment_sigma_total_m"] == pytest.approx(
        got["vo_increment_sigma_total_m"], rel=0.05)
    assert holed["vo_increment_sum_ratio"] == pytest.approx(1.0, abs=0.3)
    # a held-out span: only the increments inside it
    span = (int(gt.t_ns[100]), int(gt.t_ns[400]))
    assert increment_noise(vo, gt, CAM, span)["vo_increment_count"] == 300


def test_too_few_increments_give_none() -> None:
    """Under 20 increments inside the truth: None values, no number made up."""
    gt, R_WC, p_WC = _drive(15)
    got = increment_noise(_vo(R_WC, p_WC, np.zeros((14, 3)), np.zeros((14, 3))), gt, CAM)
    assert got["vo_increment_count"] == 0
    assert got["vo_increment_sigma_p_m"] is None
    assert got["vo_increment_sum_ratio"] is None


def test_the_note_says_when_relative_updates_assume_another_noise() -> None:
    """Only with vo_relative; off by more than 2x either way, or correlated errors."""
    m = {"vo_increment_sigma_total_m": 0.015, "vo_increment_sigma_theta_rad": 0.003,
         "vo_increment_sum_ratio": 1.1, "vo_increment_lag1": 0.05,
         "vo_increment_step_median_m": 0.8}
    assert increment_note("vio_fuse", m, FilterOptions()) is None  # poses: not its business
    rel = FilterOptions(vo_relative=True, vo_increment_sigma_p=0.01,
                        vo_increment_sigma_theta=0.002)
    assert increment_note("vio_fuse", m, rel) is None  # within 2x both
    wide = FilterOptions(vo_relative=True, vo_increment_sigma_p=0.04,
                         vo_increment_sigma_theta=0.002)
    note = increment_note("vio_run", m, wide)
    assert note is not None and note.startswith("vio_run: measured against the truth")
    assert "translation errs 0.015 per axis" in note and "rotation" not in note
    # the share of the step counts at the median step: 0.01 (+) 5 % of 0.8 m = 0.0412
    share = FilterOptions(vo_relative=True, vo_increment_sigma_p=0.01,
                          vo_increment_sigma_rel=0.05, vo_increment_sigma_theta=0.0005)
    note = increment_note("vio_fuse", m, share)
    assert note is not None and "(filter.vo_increment_sigma_p (+ _rel at the median step) 0.0412)" \
        in note and "rotation errs 0.003 per axis (filter.vo_increment_sigma_theta 0.0005)" in note
    corr = increment_note("vio_fuse", m | {"vo_increment_sum_ratio": 4.4,
                                           "vo_increment_lag1": 0.54}, rel)
    assert corr is not None and "ten sum to 4.4x what white errors would (lag 1: 0.54)" in corr
