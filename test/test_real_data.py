"""
The filter on the shared real recordings (short sweeps with the acceptance thresholds).

The full 42-case sweeps run with ``make sweeps`` (bench/run_sweeps.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio_ros.core.evaluation.fusion import (
    FusionInputs,
    metrics,
    run_fusion,
    segment,
    with_vo_clock,
)
from vio_ros.core.evaluation.sweep import SweepCase, run_case
from vio_ros.core.options import PipelineOptions
from vio_ros.tools.datasets import euroc_v102, kitti00


def euroc_inputs(d: Path) -> FusionInputs:
    return euroc_v102(d)


EUROC_CASES = [SweepCase(3.0, 0.8), SweepCase(0.5, 1.3), SweepCase(5.0, 0.7),
               SweepCase(1.0, None), SweepCase(4.0, None)]


@pytest.mark.parametrize("case", EUROC_CASES, ids=lambda c: f"x{c.vo_scale}-{c.offset}")
def test_euroc_v102_scale(data_dir: Path, case: SweepCase) -> None:
    m = run_case(case, euroc_inputs(data_dir), PipelineOptions()).metrics
    assert m["final_scale_error"] < 0.02
    assert m["t_within_5pct"] is not None and m["t_within_5pct"] < 10.0
    assert m["sigma_coverage"] >= 0.95
    assert m["ate_se3_m"] <= 1.5 * m["vo_ate_sim3_m"]
    assert m["rejected_updates"] <= 5


@pytest.mark.parametrize("offset", [1.0, None], ids=["exact", "auto"])
def test_euroc_v102_mid_flight_the_gyro_bias_from_the_vo_keeps_lambda_honest(
        data_dir: Path, offset: float | None) -> None:
    """
    No standstill (the variety's segments): the gyro bias comes from the VO's rotations.

    V1_02's gyro has 0.076 rad/s about z (the dataset's estimate); from zero an exact lambda0
    went 38 % off in 4 s with a 3 sigma of 35 % (coverage 0.90); fitted, the filter covers it.
    """
    seg = segment(euroc_inputs(data_dir), 0.0, None)
    case = SweepCase(1.0, offset)
    res = run_case(case, seg, PipelineOptions())
    m = res.metrics
    fit = m["gyro_bias_fit"]
    assert fit is not None and 0.07 < fit["b_g_rad_s"][2] < 0.085, fit
    assert m["sigma_coverage"] >= 0.95 and m["final_scale_error"] < 0.01
    assert m["scale_nees_mean"] < 2.0 and m["t_within_5pct"] < 10.0
    off = PipelineOptions()
    off.init.gyro_bias_from_vo = False
    m_off = run_case(case, seg, off).metrics
    assert m_off["gyro_bias_fit"] is None
    assert m_off["sigma_coverage"] < 0.95 and m_off["final_scale_error"] > 0.01


# A car at nearly constant speed carries little scale information: from a wrong lambda0 the
# filter alone needs 20+ s here; the batch re-check (InitOptions.scale_check_s) restarts it.
# Offset 0.9 took 17.6 s before the filter started with the alignment's gravity sigma (7.0 s).
KITTI_CASES = [SweepCase(2.0, 0.8), SweepCase(1.0, 0.9), SweepCase(0.5, 1.3),
               SweepCase(1.0, None)]


@pytest.fixture(scope="module")
def kitti(data_dir: Path) -> FusionInputs:
    return kitti00(data_dir)


@pytest.mark.parametrize("case", KITTI_CASES, ids=lambda c: f"x{c.vo_scale}-{c.offset}")
def test_kitti00_scale(kitti: FusionInputs, case: SweepCase) -> None:
    m = run_case(case, kitti, PipelineOptions()).metrics
    assert m["final_scale_error"] < 0.02
    assert m["t_within_5pct"] is not None and m["t_within_5pct"] < 10.0
    assert m["sigma_coverage"] >= 0.95
    assert m["ate_se3_m"] <= 1.5 * m["vo_ate_sim3_m"]
    if case.offset is not None and abs(case.offset - 1.0) >= 0.2:
        # 20-30 % off: the re-check saw it and restarted the filter
        assert m["scale_check"] is not None and m["scale_check"]["restarted"]
        assert m["scale_check"]["t_s"] > 0.0  # (KITTI's stamps start at 0: not "no stamp")


def test_kitti00_from_150_s_a_restarted_configured_lambda0_is_rechecked_again(
        data_dir: Path) -> None:
    """
    lambda0 0.8 x the truth: the configured re-check restarts the filter from a short window.

    Then the automatic re-check follows (18.7 s to stay within 5 % without it).
    """
    seg = segment(kitti00(data_dir, seed=1), 150.0, 150.0)
    m = run_case(SweepCase(1.0, 0.8), seg, PipelineOptions()).metrics
    assert m["scale_check"]["restarted"]  # the configured check's restart, then the second's
    assert m["scale_recheck"] is not None and m["scale_recheck"]["restarted"]
    assert m["scale_recheck"]["t_s"] > m["scale_check"]["t_s"] > 0.0
    assert m["t_within_5pct"] is not None and m["t_within_5pct"] <= 10.0
    assert m["final_scale_error"] < 0.01 and m["sigma_coverage"] >= 0.95
    off = PipelineOptions()
    off.init.auto_check_s = 0.0
    assert run_case(SweepCase(1.0, 0.8), seg, off).metrics["t_within_5pct"] > 15.0


@pytest.mark.parametrize("seed", [0, 1])
def test_kitti00_from_150_s_the_automatic_lambda0_is_rechecked(data_dir: Path, seed: int) -> None:
    """
    KITTI 00 from 150 s (cruising, then braking): the start's alignment is ~15 % off.

    The filter started from it drifted to 23 % off and needed 18-20 s to stay within 5 %; the
    re-check over the grown window restarts it late in that window (seed 0 was developed on,
    seed 1's IMU noise was not). Without the re-check the case is slow again.
    """
    seg = segment(kitti00(data_dir, seed=seed), 150.0, 150.0)
    fused = run_fusion(seg, PipelineOptions())  # the automatic lambda0: run_case's case
    m = metrics(fused, seg)
    assert m["scale_check"] is not None and m["scale_check"]["restarted"]
    assert m["t_within_5pct"] is not None and m["t_within_5pct"] <= 12.5
    assert m["sigma_coverage"] >= 0.95
    assert m["final_scale_error"] < 0.01
    # the records stay in time order, and the trajectory continues across the restart (the
    # same world frame: one VO period's driving, not a jump)
    check = fused.pipeline.scale_check
    assert check is not None
    t = np.array([x.t_ns for x in fused.records])
    assert np.all(np.diff(t) > 0)
    k = int(np.searchsorted(t, check.t_ns, side="right"))
    steps = np.linalg.norm(np.diff(np.array([x.p_WI for x in fused.records]), axis=0), axis=1)
    assert abs(steps[k - 1] - 0.5 * (steps[k - 2] + steps[k])) < 0.5  # at ~8 m/s: 0.8 m
    off = PipelineOptions()
    off.init.auto_check_s = 0.0
    slow = run_case(SweepCase(1.0, None), seg, off).metrics
    assert slow["scale_check"] is None and slow["t_within_5pct"] > 15.0


def test_real_static_euroc_frames_give_no_motion(data_dir: Path, tmp_path: Path) -> None:
    """The 95 real V1_01 frames (MAV on the floor, rotors on): no VO motion, no fused drift."""
    import json

    from vio_ros.tools import vio_run
    from vio_ros.tools.datasets import REPO

    out = tmp_path / "static"
    assert vio_run.main(["--dataset", str(data_dir / "euroc_v101"), "--config",
                         str(REPO / "config" / "euroc.yaml"), "--out", str(out), "--quiet",
                         "--no-plots"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo"]["frames"] == 95
    if m["vo"]["tracked_frames"]:  # an initialisation must then show (almost) no motion
        from vio_ros.core.io.formats import read_tum

        vo = read_tum(out / "vo.tum")
        assert float(np.max(np.linalg.norm(vo.p - vo.p[0], axis=1))) < 0.02
    assert m["standstill_updates"] >= 40  # the filter held the standstill for 4+ s
    assert m["standstill_drift_m"] < 0.05


@pytest.mark.parametrize("start_s", [0.0, 150.0, 300.0])
def test_kitti00_s_ptam_poses_are_stamped_113_ms_early(
        kitti: FusionInputs, start_s: float) -> None:
    """
    S-PTAM's poses against the IMU (synthesised from the truth), from rotation alone.

    Each 150 s segment on its own: t_imu = t_vo + 113 ms (a frame at KITTI's 9.65 Hz is
    104 ms). The VO's own Sim(3) ATE against the truth agrees: 1.55 m as stamped, 1.40 m
    with the stamps moved by +100 ms (from 0 s).
    """
    moved, est = with_vo_clock(segment(kitti, start_s, 150.0))
    assert est is not None and est.reliable
    assert est.time_offset_s == pytest.approx(0.113, abs=0.005)
    assert moved.vo_time_offset_s == est.time_offset_s


def test_euroc_v102_estimate_is_on_the_imu_clock(data_dir: Path) -> None:
    _, est = with_vo_clock(euroc_inputs(data_dir))
    assert est is not None and est.reliable and abs(est.time_offset_s) < 0.003
