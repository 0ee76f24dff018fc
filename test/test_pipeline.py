"""FusionPipeline behaviour: input validation, initialisation, re-anchoring, delayed VO."""

from __future__ import annotations

import numpy as np
import pytest

from vio_ros.core.eskf import ImuSample
from vio_ros.core.evaluation.fusion import FusionInputs, FusionResult, run_fusion
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import FilterOptions, OptionsError, PipelineOptions
from vio_ros.core.pipeline import FusionPipeline, Phase


def make(inputs: FusionInputs, options: PipelineOptions | None = None) -> FusionPipeline:
    return FusionPipeline(options or PipelineOptions(), inputs.noise, q_IC=inputs.camera.q_IC,
                          p_IC=inputs.camera.p_IC)


def _feed(p: FusionPipeline, inputs: FusionInputs) -> None:
    """Add every IMU sample and VO pose in stamp order (as run_fusion, without finish())."""
    vo = inputs.vo
    j = 0
    for s in inputs.imu.samples():
        while j < len(vo) and vo.t_ns[j] <= s.t_ns:
            p.add_vo(PoseMeasurement(int(vo.t_ns[j]), vo.p[j], vo.q[j]))
            j += 1
        p.add_imu(s)


def test_the_fused_ate_is_split_into_the_causal_output_and_after_the_start(
        sim_drive: FusionInputs) -> None:
    """ate_se3_causal_m leaves the window's replay out; ate_se3_after_10s_m starts 10 s in."""
    from vio_ros.core.evaluation.alignment import ate_rms, umeyama
    from vio_ros.core.evaluation.fusion import common_camera_positions, fused_span, metrics
    from vio_ros.core.evaluation.sweep import CaseResult, SweepCase, summarize

    r = run_fusion(sim_drive, PipelineOptions())
    m = metrics(r, sim_drive)
    gt = sim_drive.gt
    assert gt is not None
    recs = [x for x in r.records if gt.t_ns[0] <= x.t_ns <= gt.t_ns[-1]]
    replayed = np.array([x.replayed for x in recs])
    assert 10 < replayed.sum() < len(recs) - 200  # the drive's start window is replayed
    t = np.array([x.t_ns for x in recs], dtype=np.int64)
    P = np.array([x.p_WI for x in recs])
    G = gt.interpolate(t).p

    def ate(keep: np.ndarray) -> float:
        return ate_rms(P[keep], G[keep], umeyama(P[keep], G[keep], with_scale=False))

    everything = np.ones(len(recs), dtype=bool)
    assert m["ate_se3_m"] == pytest.approx(ate(everything), rel=1e-9)
    assert m["ate_se3_causal_m"] == pytest.approx(ate(~replayed), rel=1e-9)
    assert m["ate_se3_causal_m"] != pytest.approx(m["ate_se3_m"], rel=1e-6)
    late = t >= t[0] + 10_000_000_000
    assert 100 < late.sum() <= len(recs) - 100
    assert m["ate_se3_after_10s_m"] == pytest.approx(ate(late), rel=1e-9)
    span = fused_span(sim_drive)
    assert span is not None
    vo_c, gt_c = common_camera_positions(r.vo, gt, sim_drive.camera, (int(t[0]) + 10**10, span[1]))
    assert m["vo_ate_sim3_after_10s_m"] == pytest.approx(
        ate_rms(vo_c, gt_c, umeyama(vo_c, gt_c)), rel=1e-9)
    assert m["vo_ate_sim3_after_10s_m"] != pytest.approx(m["vo_ate_sim3_m"], rel=1e-6)
    # the scale figures over the causal records, by hand: NEES, 3 sigma coverage, t5
    causal = [x for x in r.records if not x.replayed]
    lam = m["true_scale"]
    sc = np.array([x.scale for x in causal])
    sg = np.array([x.scale_sigma for x in causal])
    assert m["scale_nees_mean"] == pytest.approx(float(np.mean(((sc - lam) / sg) ** 2)))
    assert m["sigma_coverage"] == pytest.approx(float(np.mean(np.abs(sc - lam) <= 3 * sg)))
    s = summarize([CaseResult(SweepCase(1.0, None), m, np.zeros(0), np.zeros(0))])
    assert s["max_ate_ratio_causal"] == pytest.approx(
        m["ate_se3_causal_m"] / m["vo_ate_sim3_m"], rel=1e-12)
    assert s["max_ate_ratio_after_10s"] == pytest.approx(
        m["ate_se3_after_10s_m"] / m["vo_ate_sim3_after_10s_m"], rel=1e-12)


def test_bad_vo_quaternions_are_counted_not_fatal(sim_drive: FusionInputs) -> None:
    p = make(sim_drive)
    for s in list(sim_drive.imu.samples())[:400]:
        p.add_imu(s)
    t = int(sim_drive.imu.t_ns[10])
    p.add_vo(PoseMeasurement(t, np.zeros(3), np.zeros(4)))
    p.add_vo(PoseMeasurement(t, np.zeros(3), np.array([2.0, 0.0, 0.0, 0.0])))
    p.add_vo(PoseMeasurement(t, np.zeros(3), np.array([0.85, 0.0, 0.0, 0.0])))
    p.add_vo(PoseMeasurement(t, np.zeros(3), np.array([1.15, 0.0, 0.0, 0.0])))
    assert p.stats.reasons["bad_quaternion"] == 4 and p.stats.vo_poses == 0
    p.add_vo(PoseMeasurement(t, np.zeros(3), np.array([np.nan, 0.0, 0.0, 0.0])))
    p.add_vo(PoseMeasurement(t, np.array([0.0, np.inf, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])))
    assert p.stats.reasons["non_finite"] == 2 and p.stats.vo_poses == 0
    p.add_vo(PoseMeasurement(t, np.zeros(3), np.array([1.0001, 0.0, 0.0, 0.0])))
    assert p.stats.vo_poses == 1  # rounding is normalised, not rejected


def test_bad_imu_samples_are_counted_not_fatal(sim_drive: FusionInputs) -> None:
    p = make(sim_drive)
    s = list(sim_drive.imu.samples())
    assert p.add_imu(s[0])
    assert not p.add_imu(s[0])  # duplicate stamp
    assert not p.add_imu(ImuSample(s[1].t_ns, np.array([np.nan, 0, 0]), s[1].a))
    assert "NaN" in p.last_imu_problem
    # finite but beyond any IMU's range: 1e300 rad/s overflowed the attitude step (a
    # traceback), 1e10 would have poisoned the attitude and P for good
    assert not p.add_imu(ImuSample(s[1].t_ns, np.array([0.0, 1e300, 0.0]), s[1].a))
    assert "angular rate 1e+300 rad/s beyond 100" in p.last_imu_problem
    assert not p.add_imu(ImuSample(s[1].t_ns, s[1].w, np.array([0.0, 0.0, 6e3])))
    assert "specific force 6000 m/s^2" in p.last_imu_problem
    assert p.add_imu(s[1])
    assert p.stats.imu_rejected == 4 and p.stats.imu_samples == 2
    assert p.stats.imu_reasons == {"stamp": 1, "non_finite": 1, "out_of_range": 2}
    assert p.stats.copy().imu_reasons is not p.stats.imu_reasons
    tight = make(sim_drive, PipelineOptions(filter=FilterOptions(max_gyro_rad_s=0.5)))
    assert tight.add_imu(s[0])
    assert not tight.add_imu(ImuSample(s[1].t_ns, np.array([0.0, 0.0, 0.6]), s[1].a))
    assert "beyond 0.5 rad/s" in tight.last_imu_problem


def test_initialises_runs_and_detects_the_standstill(sim_drive: FusionInputs) -> None:
    r = run_fusion(sim_drive, PipelineOptions())
    p = r.pipeline
    assert p.phase is Phase.RUNNING and p.static is not None
    assert p.alignment is not None and abs(p.alignment.scale / 2.5 - 1) < 0.3
    assert p.init_ns is not None and p.first_vo_ns is not None
    assert [rec.replayed for rec in r.records].count(False) > 200


def test_delayed_vo_gives_the_same_result_as_in_order(sim_drive: FusionInputs) -> None:
    """Every VO pose delivered 60 ms late (as from a VO thread) changes nothing."""
    a = run_fusion(sim_drive, PipelineOptions())
    p = make(sim_drive)
    vo = sim_drive.vo
    j = 0
    for s in sim_drive.imu.samples():
        while j < len(vo) and vo.t_ns[j] + 60_000_000 <= s.t_ns:
            p.add_vo(PoseMeasurement(int(vo.t_ns[j]), vo.p[j], vo.q[j]))
            j += 1
        p.add_imu(s)
    assert abs(p.records[-1].scale - a.records[-1].scale) < 1e-6
    np.testing.assert_allclose(p.records[-1].p_WI, a.records[-1].p_WI, atol=1e-6)


def test_new_vo_map_reanchors_and_inflates_the_scale_sigma(sim_drive: FusionInputs) -> None:
    p = make(sim_drive)
    vo = sim_drive.vo
    j = 0
    sig_before = None
    for s in sim_drive.imu.samples():
        while j < len(vo) and vo.t_ns[j] <= s.t_ns:
            new_map = j >= 250
            pos = vo.p[j] * (1.5 if new_map else 1.0) + (100.0 if new_map else 0.0)
            if j == 250:
                sig_before = p.filter.scale_sigma()
            p.add_vo(PoseMeasurement(int(vo.t_ns[j]), pos, vo.q[j], map_id=1 if new_map else 0))
            j += 1
        p.add_imu(s)
    assert p.stats.reanchors == 1
    assert sig_before is not None
    # the new map's unit is 1.5x the old one: the filter follows without rejections
    assert abs(p.records[-1].scale / (2.5 * 1.5) - 1.0) < 0.05
    assert p.stats.rejected_updates < 5


def test_vo_spike_is_gated_and_counted(sim_drive: FusionInputs) -> None:
    p = make(sim_drive)
    vo = sim_drive.vo
    j = 0
    for s in sim_drive.imu.samples():
        while j < len(vo) and vo.t_ns[j] <= s.t_ns:
            pos = vo.p[j] + (np.array([20.0, 0, 0]) if j == 300 else 0.0)
            p.add_vo(PoseMeasurement(int(vo.t_ns[j]), pos, vo.q[j]))
            j += 1
        p.add_imu(s)
    assert p.stats.rejected_updates == 1 and p.stats.reasons == {"gated": 1}
    assert p.stats.reanchors == 0


@pytest.mark.parametrize("limit", [5, 2])
def test_a_vo_jump_is_gated_that_many_times_then_reanchored(sim_drive: FusionInputs,
                                                            limit: int) -> None:
    """From pose 300 on the VO sits 20 m off: max_consecutive_rejections gated, then one anchor."""
    o = PipelineOptions()
    o.filter.max_consecutive_rejections = limit
    p = make(sim_drive, o)
    vo = sim_drive.vo
    j = 0
    for s in sim_drive.imu.samples():
        while j < len(vo) and vo.t_ns[j] <= s.t_ns:
            pos = vo.p[j] + (np.array([20.0, 0, 0]) if j >= 300 else 0.0)
            p.add_vo(PoseMeasurement(int(vo.t_ns[j]), pos, vo.q[j]))
            j += 1
        p.add_imu(s)
    assert p.stats.reasons == {"gated": limit} and p.stats.rejected_updates == limit
    assert p.stats.reanchors == 1
    assert p.records[-1].accepted


@pytest.mark.parametrize("junk", ["frozen", "zeros"])
def test_a_faulty_vo_is_coasted_through_not_reanchored_on(sim_drive: FusionInputs,
                                                          junk: str) -> None:
    """
    4 s of a VO stuck at its last pose, or at zeros, mid-drive: gated, V kept, lambda kept.

    Re-anchoring on such poses (every max_consecutive_rejections of them) moved V onto junk,
    and the VO's return then gated again: 2 s of them ended lambda 22 % off (16 re-anchors),
    4 s 99 % off (38).
    """
    import dataclasses

    from vio_ros.core.evaluation.fusion import metrics
    from vio_ros.core.trajectory import Trajectory

    clean = run_fusion(sim_drive, PipelineOptions()).records[-1].scale
    vo = sim_drive.vo
    i0 = len(vo) // 2
    p = vo.p.copy()
    p[i0:i0 + 40] = p[i0 - 1] if junk == "frozen" else 0.0
    bad = dataclasses.replace(sim_drive, vo=Trajectory(vo.t_ns, p, vo.q))
    r = run_fusion(bad, PipelineOptions())
    st = r.pipeline.stats
    assert st.reanchors == 0 and st.faulty_vo_runs == 1
    # every junk pose (the first frozen one may pass: 0.1 s of motion off), nothing after them
    assert 39 <= st.rejected_updates <= 40
    assert abs(r.records[-1].scale / clean - 1.0) < 0.005
    assert r.records[-1].accepted
    # the truth metrics leave the junk out of the GT -> VO similarity (else: -0.2 % / -6.8 %)
    m, m_clean = metrics(r, bad), metrics(run_fusion(sim_drive, PipelineOptions()), sim_drive)
    assert 30 <= m["truth_outlier_vo_poses"] <= 40 and m_clean["truth_outlier_vo_poses"] == 0
    assert m["true_scale"] == pytest.approx(m_clean["true_scale"], rel=1e-3)


def test_invalid_options_fail_naming_the_option(sim_drive: FusionInputs) -> None:
    o = PipelineOptions()
    o.filter.nis_gate_probability = 1.5
    try:
        make(sim_drive, o)
    except OptionsError as err:
        assert "FilterOptions.nis_gate_probability" in str(err)
    else:
        raise AssertionError("no error")


def test_camera_extrinsics_can_be_estimated(sim_drive: FusionInputs) -> None:
    """
    Estimate q_IC and p_IC from a start 2 deg / 5 cm off.

    The filter still converges and moves the extrinsics towards the truth.
    """
    from vio_ros.core.geometry import quat_exp, quat_multiply, small_angle_error

    true_q, true_p = sim_drive.camera.q_IC, sim_drive.camera.p_IC
    o = PipelineOptions()
    o.filter.estimate_cam_rotation = True
    o.filter.estimate_cam_position = True
    o.filter.sigma_cam_rotation0 = 0.05
    o.filter.sigma_cam_position0 = 0.1
    q0 = quat_multiply(true_q, quat_exp(np.array([0.0, 0.035, 0.0])))
    p0 = true_p + np.array([0.05, 0.0, 0.0])
    p = FusionPipeline(o, sim_drive.noise, q_IC=q0, p_IC=p0)
    _feed(p, sim_drive)
    x = p.filter.x
    assert np.linalg.norm(small_angle_error(x.q_IC, true_q)) < 0.5 * 0.035
    assert abs(p.records[-1].scale / 2.5 - 1.0) < 0.03
    assert p.stats.rejected_updates <= 2
    # the extrinsics' sigma shrank from its start (0.05 rad, 0.1 m) and covers the error; the
    # rotation's third axis is at 3.2 sigma (0.0136 rad against 0.0043): over-confident
    sig = p.filter.sigma()
    assert np.all(sig[22:25] < 0.5 * 0.05) and np.all(sig[25:28] < 0.1)
    assert np.all(np.abs(x.p_IC - true_p) < 3.0 * sig[25:28])
    assert np.all(np.abs(small_angle_error(x.q_IC, true_q)) < 3.5 * sig[22:25])


def _cruise(rate_vo: float) -> FusionPipeline:
    """2 s of IMU at a constant 0.02 rad/s yaw rate (it looks still) and VO rotating at rate_vo."""
    from vio_ros.core.geometry import quat_exp
    from vio_ros.core.options import ImuNoise

    p = FusionPipeline(PipelineOptions(), ImuNoise(), q_IC=np.array([1.0, 0, 0, 0]),
                       p_IC=np.zeros(3))
    w, a = np.array([0.0, 0.0, 0.02]), np.array([0.0, 0.0, 9.81])
    for k in range(401):
        t = k * 5_000_000
        if k % 20 == 0:
            p.add_vo(PoseMeasurement(t, np.array([0.1 * k, 0.0, 0.0]),
                                     quat_exp(np.array([0.0, 0.0, rate_vo * t * 1e-9]))))
        p.add_imu(ImuSample(t, w, a))
    return p


def test_a_standstill_the_vo_sees_turning_is_dropped() -> None:
    """Constant velocity looks still to an IMU: the VO's rotation tells a cruising car apart."""
    turning = _cruise(0.02)
    assert turning.static is None and turning.stats.reasons.get("standstill_rotating") == 1
    still = _cruise(0.0)  # the VO agrees with a standstill (its rate is the gyro's bias)
    assert still.static is not None and "standstill_rotating" not in still.stats.reasons
    np.testing.assert_allclose(still.static.gyro_bias, [0.0, 0.0, 0.02], atol=1e-9)


def test_scale_diagnostics_read_the_vo_unit_three_ways(sim_drive: FusionInputs) -> None:
    from vio_ros.core.evaluation.fusion import scale_diagnostics

    r = run_fusion(sim_drive, PipelineOptions())
    p = r.pipeline
    assert p.init_ns is not None and sim_drive.gt is not None
    d = scale_diagnostics(r.records, sim_drive.vo, sim_drive.gt, sim_drive.camera, p.init_ns)
    assert d["vo_mean_unit"] == pytest.approx(2.5, rel=0.01)  # the simulated VO's unit
    assert d["final_scale_error_vs_mean_unit"] < 0.02
    assert d["max_scale_error_after_s"] < 0.05
    assert d["local_scale_error_median"] < 0.03
    assert d["local_scale_error_median"] <= d["local_scale_error_max"] < 0.2
    # lambda's 3 sigma against the local unit, every 1 s: honest here; a sigma 1000x too
    # small covers nothing
    assert d["local_samples"] >= 10 and d["local_sigma_coverage"] >= 0.95
    assert d["local_scale_nees_mean"] < 3.0
    import dataclasses

    tight = [dataclasses.replace(x, scale_sigma=1e-3 * x.scale_sigma) for x in r.records]
    bad = scale_diagnostics(tight, sim_drive.vo, sim_drive.gt, sim_drive.camera, p.init_ns)
    assert bad["local_sigma_coverage"] < 0.5 and bad["local_scale_nees_mean"] > 100.0
    late = scale_diagnostics(r.records, sim_drive.vo, sim_drive.gt, sim_drive.camera,
                             p.init_ns, after_s=1e6)
    assert late["max_scale_error_after_s"] is None  # no record that late


def _with_lambda0(inputs: FusionInputs, lam0: float,
                  check_s: float | None = None, refine: bool = False) -> FusionResult:
    """Run with lambda0 given (by default not refined over the start window: the re-check's)."""
    o = PipelineOptions()
    o.init.initial_scale = lam0
    o.init.refine_configured_scale = refine
    if check_s is not None:
        o.init.scale_check_s = check_s
    return run_fusion(inputs, o)


def test_a_wrong_lambda0_is_rechecked_and_the_filter_restarted(sim_drive: FusionInputs) -> None:
    """lambda0 at half the truth: the batch re-check restarts the filter from the alignment."""
    from vio_ros.core.evaluation.fusion import metrics

    r = _with_lambda0(sim_drive, 0.5 * 2.5)
    p, c = r.pipeline, r.pipeline.scale_check
    assert c is not None and c.restarted and p.stats.reasons["scale_restart"] == 1
    assert c.alignment_scale == pytest.approx(2.5, rel=3 * c.alignment_sigma / c.alignment_scale)
    t = np.array([x.t_ns for x in r.records])
    assert np.all(np.diff(t) > 0)  # the replay does not emit what was already output
    assert p.stats.updates <= p.stats.vo_poses  # replayed updates are not counted twice
    assert r.records[-1].scale == pytest.approx(2.5, rel=0.01)
    # the world frame stays: the first record after the restart continues the trajectory
    k = int(np.searchsorted(t, c.t_ns, side="right"))
    P = np.array([x.p_WI for x in r.records])
    steps = np.linalg.norm(np.diff(P, axis=0), axis=1)
    # one VO period's driving (+ the correction), not a new origin tens of metres away
    assert abs(steps[k - 1] - 0.5 * (steps[k - 2] + steps[k])) < 0.3
    m = metrics(r, sim_drive)
    assert m["scale_check"]["restarted"] is True and m["scale_check"]["t_s"] > 0.0


def test_a_configured_lambda0_is_refined_over_the_start_window(sim_drive: FusionInputs) -> None:
    """One pass over the window, undone, then the start from its lambda (std sigma_s0)."""
    from vio_ros.core.evaluation.fusion import metrics

    on, off = (_with_lambda0(sim_drive, 0.6 * 2.5, refine=r) for r in (True, False))
    for r in (on, off):
        t = np.array([x.t_ns for x in r.records])
        assert np.all(np.diff(t) > 0)  # the undone pass leaves no records behind
        assert r.pipeline.stats.updates <= r.pipeline.stats.vo_poses  # nor counts
    first = r.pipeline.first_vo_ns
    assert first is not None
    # the window's replayed records: from lambda0 (0.6x) without, from the refined one with
    head = [(x.scale / 2.5, x.scale_sigma / x.scale) for x in on.records
            if x.replayed and x.t_ns >= first][:3]
    head_off = [x.scale / 2.5 for x in off.records if x.replayed and x.t_ns >= first][:3]
    assert head_off[0] == pytest.approx(0.6, abs=0.01)
    assert abs(head[0][0] - 1.0) < 0.1, head
    assert head[0][1] == pytest.approx(PipelineOptions().filter.sigma_s0, rel=0.05)
    m_on, m_off = metrics(on, sim_drive), metrics(off, sim_drive)
    assert m_on["ate_se3_m"] < 0.9 * m_off["ate_se3_m"], (m_on["ate_se3_m"], m_off["ate_se3_m"])
    assert m_on["final_scale_error"] < 0.01 and m_on["sigma_coverage"] >= 0.95


def test_a_right_lambda0_passes_the_recheck_and_the_check_can_be_off(
        sim_drive: FusionInputs) -> None:
    r = _with_lambda0(sim_drive, 2.5)
    c = r.pipeline.scale_check
    assert c is not None and not c.restarted and "scale_restart" not in r.pipeline.stats.reasons
    off = _with_lambda0(sim_drive, 0.5 * 2.5, check_s=0.0)
    assert off.pipeline.scale_check is None
    # the automatic lambda0 is re-checked too, by the alignment over the grown window: a
    # right start passes it; off, nothing is checked
    auto = run_fusion(sim_drive, PipelineOptions())
    c = auto.pipeline.scale_check
    assert c is not None and not c.restarted
    assert c.alignment_scale == pytest.approx(2.5, rel=3 * c.alignment_sigma / c.alignment_scale)
    o = PipelineOptions()
    o.init.auto_check_s = 0.0
    assert run_fusion(sim_drive, o).pipeline.scale_check is None


def test_the_recheck_stops_on_a_new_map_and_after_its_time_and_returns_a_late_restart(
        sim_drive: FusionInputs) -> None:
    """The re-check alone: what stops it, and the restart it hands the pipeline."""
    from vio_ros.core.eskf import Eskf
    from vio_ros.core.options import ImuNoise
    from vio_ros.core.scale_check import Aligner, ScaleRecheck

    o = PipelineOptions()
    aligner = Aligner(o, sim_drive.camera.q_IC, sim_drive.camera.p_IC, lambda: np.zeros(3))
    vo, imu = sim_drive.vo, sim_drive.imu
    poses = [PoseMeasurement(int(vo.t_ns[j]), vo.p[j], vo.q[j]) for j in range(len(vo))]
    samples = [ImuSample(int(imu.t_ns[k]), imu.w[k], imu.a[k]) for k in range(len(imu))]
    f = Eskf(o.filter, ImuNoise())
    f.x.s = float(np.log(2.5 * 1.4))  # a running filter 40 % off, believed to 1 %
    f.P[:] = np.eye(len(f.P)) * 1e-4
    rc = ScaleRecheck(aligner)
    assert not rc.active
    rc.start(samples[:1], poses[:40], None, auto_sigma=0.1)
    assert rc.active
    rc.observe(PoseMeasurement(poses[40].t_ns, poses[40].p_VC, poses[40].q_VC, map_id=1), f)
    assert not rc.active and rc.scale_check is None  # a new map: no more re-checks
    rc.start(samples[:1], poses[:40], None, auto_sigma=0.1)
    late = [p for p in poses if p.t_ns > poses[0].t_ns + int((o.init.auto_check_s + 1) * 1e9)]
    assert rc.observe(late[0], f) is None and not rc.active  # after auto_check_s: done
    # with the data since the start it sees the filter's 40 %, and asks for a late restart
    k = int(np.searchsorted(imu.t_ns, poses[40].t_ns, side="right"))
    rc.start([s for s in samples[:k] if s.t_ns >= poses[0].t_ns - 10_000_000], poses[:40], None,
             auto_sigma=0.5)
    restart = None
    for p in poses[40:]:
        while k < len(samples) and samples[k].t_ns <= p.t_ns:
            rc.add_imu(samples[k])
            k += 1
        restart = rc.observe(p, f)
        if restart is not None or not rc.active:
            break
    assert restart is not None and restart.late and not rc.active
    assert rc.scale_check is not None and rc.scale_check.restarted
    assert restart.alignment.scale == pytest.approx(2.5, rel=0.1)
    assert restart.imu[0].t_ns <= restart.poses[0].t_ns


def test_records_can_be_bounded_for_a_long_running_node(sim_drive: FusionInputs) -> None:
    full = run_fusion(sim_drive, PipelineOptions())
    p = run_fusion(sim_drive, PipelineOptions(), keep_records=50).pipeline
    assert 50 <= len(p.records) <= 100 and len(full.records) > 300
    assert p.records[-1].t_ns == full.records[-1].t_ns
    assert p.records[-1].scale == pytest.approx(full.records[-1].scale, rel=1e-9)
    with pytest.raises(ValueError, match="keep_records"):
        FusionPipeline(PipelineOptions(), sim_drive.noise, q_IC=sim_drive.camera.q_IC,
                       p_IC=sim_drive.camera.p_IC, keep_records=0)


def test_an_alignment_that_never_succeeds_keeps_memory_bounded() -> None:
    """A VO that reports no motion for a minute: the pipeline waits, its buffers do not grow."""
    from vio_ros.core.options import ImuNoise

    p = FusionPipeline(PipelineOptions(), ImuNoise(), q_IC=np.array([1.0, 0, 0, 0]),
                       p_IC=np.zeros(3))
    rng = np.random.default_rng(0)
    for k in range(200 * 60):  # 60 s at 200 Hz, a vibrating vehicle that goes nowhere
        t = k * 5_000_000
        if k % 20 == 0:
            p.add_vo(PoseMeasurement(t, rng.normal(0.0, 1e-3, 3), np.array([1.0, 0, 0, 0])))
        p.add_imu(ImuSample(t, rng.normal(0.0, 0.05, 3),
                            np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.5, 3)))
    assert p.phase is Phase.ALIGNING
    horizon_s = p.options.init.align_max_window_s + p.options.filter.buffer_duration_s + 2.0
    assert len(p._imu) < 200 * horizon_s
    assert len(p.still.att_at) <= len(p._window) + 1


def test_out_of_order_and_duplicate_vo_poses_are_dropped_and_counted(
        sim_drive: FusionInputs) -> None:
    """In every phase a pose at or before the newest one taken is dropped (reason out_of_order)."""
    a = run_fusion(sim_drive, PipelineOptions())
    p = make(sim_drive)
    vo = sim_drive.vo
    j = 0
    extra = 0
    for s in sim_drive.imu.samples():
        while j < len(vo) and vo.t_ns[j] <= s.t_ns:
            pose = PoseMeasurement(int(vo.t_ns[j]), vo.p[j], vo.q[j])
            p.add_vo(pose)
            if j % 7 == 3:  # a duplicate, and an older pose once more
                p.add_vo(pose)
                p.add_vo(PoseMeasurement(int(vo.t_ns[j - 1]), vo.p[j - 1], vo.q[j - 1]))
                extra += 2
            j += 1
        p.add_imu(s)
    assert p.stats.reasons["out_of_order"] == extra > 50
    assert p.stats.vo_poses == len(vo)
    assert p.stats.updates == a.pipeline.stats.updates
    np.testing.assert_allclose(p.filter.x.p_WI, a.pipeline.filter.x.p_WI, atol=1e-9)


def _dead_reckons_until_the_filter_starts(q: FusionPipeline, inputs: FusionInputs,
                                          vo_from_ns: int) -> bool:
    """Feed the IMU and the VO poses from ``vo_from_ns``; dead reckoning, then the filter."""
    vo = inputs.vo
    j = int(np.searchsorted(vo.t_ns, vo_from_ns))
    seen = False
    for s in inputs.imu.samples():
        while j < len(vo) and vo.t_ns[j] <= s.t_ns:
            q.add_vo(PoseMeasurement(int(vo.t_ns[j]), vo.p[j], vo.q[j]))
            j += 1
        q.add_imu(s)
        seen |= q.dead_reckoning
        assert not (q.dead_reckoning and q.phase is Phase.RUNNING)
    return seen and q.phase is Phase.RUNNING and not q.dead_reckoning


def test_dead_reckoning_after_the_standstill_until_the_filter_starts(
        sim_drive: FusionInputs) -> None:
    """No VO: after the standstill the filter runs on the IMU alone, its sigma growing."""
    p = make(sim_drive)
    sigmas: list[float] = []
    for s in sim_drive.imu.samples():
        p.add_imu(s)
        if p.dead_reckoning:
            sigmas.append(float(np.linalg.norm(p.filter.sigma()[0:3])))
    assert p.motion_ns is not None and p.phase is Phase.WAITING and p.dead_reckoning
    assert len(sigmas) > 1000
    assert np.all(np.diff(sigmas) >= -1e-9) and sigmas[-1] > 10 * sigmas[0]
    # a VO that starts with the motion (a monocular VO needs it): dead reckoning ends when the
    # alignment starts the filter
    q = make(sim_drive)
    assert _dead_reckons_until_the_filter_starts(q, sim_drive, p.motion_ns)


def test_dead_reckoning_from_a_moving_start(sim_drive: FusionInputs,
                                            moving_drive: FusionInputs) -> None:
    """Moving from the first sample: IMU odometry after static_window_s, honest sigma."""
    from vio_ros.core.geometry import quat_to_rot

    assert sim_drive.gt is not None
    moving = moving_drive
    p = make(moving)
    t_first = None
    sig_p: list[float] = []
    tilt_err: list[tuple[float, float]] = []
    gt = sim_drive.gt
    for s in moving.imu.samples():
        p.add_imu(s)
        assert not p.holding  # never a standstill here
        if p.dead_reckoning:
            t_first = s.t_ns if t_first is None else t_first
            sig = p.filter.sigma()
            sig_p.append(float(np.linalg.norm(sig[0:3])))
            k = int(np.searchsorted(gt.t_ns, s.t_ns))
            if k < len(gt) and len(sig_p) % 50 == 1:
                z = np.array([0.0, 0.0, 1.0])
                up_est = quat_to_rot(p.filter.x.q_WI).T @ z
                up_true = quat_to_rot(gt.q[k]).T @ z
                err = float(np.arccos(np.clip(up_est @ up_true, -1.0, 1.0)))
                tilt_err.append((err, float(np.hypot(sig[6], sig[7]))))
    assert t_first is not None and p.motion_ns == int(moving.imu.t_ns[0])
    # odometry from static_window_s (0.5 s) after the first sample, and on until the end
    assert (t_first - int(moving.imu.t_ns[0])) * 1e-9 <= 0.52
    assert p.dead_reckoning and len(sig_p) > 0.95 * len(moving.imu)
    assert np.all(np.diff(sig_p) >= -1e-9) and sig_p[-1] > 100.0  # unknown speed: it grows
    # the tilt from the mean accelerometer is inside 3 sigma, and sigma is not vacuous
    errs = np.array(tilt_err)
    assert np.all(errs[:, 0] < 3.0 * errs[:, 1]), errs[errs[:, 0] >= 3.0 * errs[:, 1]]
    assert errs[0, 1] < 1.0 and np.all(errs[:, 0] > 0.2 * errs[:, 1])  # 4 m/s^2 forward
    # with the VO, the alignment takes over from the dead reckoning
    assert _dead_reckons_until_the_filter_starts(make(moving), moving, 0)
    # off: nothing before the alignment
    off = PipelineOptions()
    off.init.moving_start_speed_sigma = 0.0
    r = make(moving, off)
    for s in list(moving.imu.samples())[:1000]:
        r.add_imu(s)
        assert not r.dead_reckoning and not r.holding


def test_the_velocity_prior_for_a_configured_lambda0_takes_the_lever_arm_off() -> None:
    """A body turning on the spot: its camera 2 m ahead moves at 1 m/s, the body does not."""
    from collections import deque

    from vio_ros.core.geometry import rot_to_quat, so3_exp
    from vio_ros.core.options import ImuNoise

    p_IC = np.array([2.0, 0.0, 0.0])
    pipe = FusionPipeline(PipelineOptions(), ImuNoise(), q_IC=np.array([1.0, 0.0, 0.0, 0.0]),
                          p_IC=p_IC)
    w = np.array([0.0, 0.0, 0.5])
    lam = 3.0
    poses = []
    for k in range(21):  # 20 Hz over 1 s; V = W, camera = body orientation
        t = k * 0.05
        R = so3_exp(w * t)
        poses.append(PoseMeasurement(10**9 + k * 50_000_000, lam * (R @ p_IC), rot_to_quat(R)))
    pipe._window = poses
    pipe._imu = deque(ImuSample(10**9 + k * 5_000_000, w, np.array([0.0, 0.0, 9.81]))
                      for k in range(201))
    v = pipe._body_velocity_from_vo(lam)
    assert np.linalg.norm(v) < 0.05, v  # the camera's own velocity is 1 m/s (fit: 2.4 %)


def test_a_clip_shorter_than_the_longest_window_starts_at_the_end_of_the_data(
        sim_drive: FusionInputs) -> None:
    """
    An alignment that never gets precise enough starts the filter when the data end.

    Its lambda0 and std are the whole window's (honest: the truth inside 3 sigma); every
    record is a replay. Without finish() the run has no metric estimate at all.
    """
    from vio_ros.core.evaluation.fusion import segment

    clip = segment(sim_drive, 0.0, 9.0)  # a 2 s standstill, then 7 s of motion
    options = PipelineOptions()
    options.init.align_target_rel_sigma = 1e-6  # never precise enough during the clip
    p = make(clip, options)
    _feed(p, clip)
    assert p.phase is Phase.ALIGNING and not p.records
    p.finish()
    assert p.phase is Phase.RUNNING and p.started_at_end
    a = p.alignment
    assert a is not None and abs(a.scale - 2.5) < 3.0 * a.scale_sigma
    assert a.rel_sigma > 1e-6
    assert len(p.records) > 50 and all(r.replayed for r in p.records)
    last = p.records[-1]
    assert abs(last.scale - 2.5) < 3.0 * last.scale_sigma
    # the whole drive: the filter starts on its own; finish() then changes nothing
    r = run_fusion(sim_drive, PipelineOptions())
    assert r.pipeline.phase is Phase.RUNNING and not r.pipeline.started_at_end
    n = len(r.pipeline.records)
    r.pipeline.finish()
    assert len(r.pipeline.records) == n


def test_a_confidently_wrong_lambda_is_reopened_after_repeated_jumps(
        sim_drive: FusionInputs) -> None:
    """
    lambda0 at 0.6 x the truth, believed to 0.5 %, no re-check: the updates are gated.

    Each run of gated updates re-anchors the position; a second one within
    ``diverged_window_s`` opens lambda's variance, and lambda moves to the truth. With the
    window at 0 (each run taken for a VO jump) the filter re-anchors for ever and lambda stays.
    The mechanism is shown with the VO's clock offset not estimated: estimated, the stuck
    filter's td takes up some of the misfit (61 +- 33 ms, 9 re-anchors, lambda 27 % off).
    """
    def run(window_s: float, td: bool) -> FusionResult:
        o = PipelineOptions()
        o.init.initial_scale, o.init.scale_check_s = 0.6 * 2.5, 0.0
        o.filter.sigma_s0, o.filter.diverged_window_s = 0.005, window_s
        o.filter.estimate_time_offset = td
        return run_fusion(sim_drive, o)

    stuck, fixed = run(0.0, False), run(10.0, False)
    assert stuck.pipeline.stats.reanchors > 20
    assert abs(stuck.records[-1].scale / 2.5 - 1.0) > 0.3
    for f in (fixed, run(10.0, True)):  # and with the clock offset estimated
        assert 2 <= f.pipeline.stats.reanchors <= 4
        assert abs(f.records[-1].scale / 2.5 - 1.0) < 0.15
        late = [r for r in f.records if r.t_ns > f.records[-1].t_ns - 20_000_000_000]
        assert all(r.accepted for r in late)


def test_the_wander_model_s_mean_unit_covers_the_one_scale_truth(
        sim_drive: FusionInputs) -> None:
    """
    A VO whose unit wanders +-3 % (15 s period) about the true 2.5: lambda follows the unit.

    Held against the truth (one scale over the run), lambda's 3 sigma misses it for 9 % of
    the run without the wander model; with it, the mean unit exp(m) and its std cover it
    throughout (NEES near 1). A VO with a constant unit: the mean ends within 0.5 %.
    """
    import dataclasses

    from vio_ros.core.evaluation.fusion import metrics
    from vio_ros.core.trajectory import Trajectory

    vo = sim_drive.vo
    t = (vo.t_ns - vo.t_ns[0]) * 1e-9
    f = 1.0 + 0.03 * np.sin(2.0 * np.pi * t / 15.0)
    p = np.vstack([vo.p[:1], vo.p[0] + np.cumsum(np.diff(vo.p, axis=0) * f[1:, None], axis=0)])
    wandering = dataclasses.replace(sim_drive, vo=Trajectory(vo.t_ns, p, vo.q))

    def run(inputs: FusionInputs, sigma_w: float) -> dict[str, float]:
        o = PipelineOptions()
        o.filter.scale_wander_sigma, o.filter.scale_wander_tau_s = sigma_w, 10.0
        return metrics(run_fusion(inputs, o), inputs)

    plain, model = run(wandering, 0.0), run(wandering, 0.02)
    assert plain["sigma_coverage"] < 0.95 and plain["mean_scale_sigma_coverage"] is None
    assert model["mean_scale_sigma_coverage"] >= 0.99
    assert 0.3 < model["mean_scale_nees_mean"] < 3.0
    const = run(sim_drive, 0.02)
    assert const["mean_scale_final_error"] < 0.005
    assert const["mean_scale_t_within_5pct"] is not None


def test_a_moving_start_fits_the_gyro_bias_to_the_vo_rotations(
        sim_drive: FusionInputs, moving_drive: FusionInputs) -> None:
    """No standstill: the gyro bias from the VO's rotations starts the alignment and filter."""
    from dataclasses import replace

    from vio_ros.core.evaluation.fusion import metrics
    from vio_ros.core.io.formats import ImuData

    b = np.array([0.01, -0.03, 0.06])  # a real MEMS gyro's (EuRoC's: 0.076 rad/s about z)
    imu = moving_drive.imu
    biased = replace(moving_drive, imu=ImuData(imu.t_ns, imu.w + b, imu.a))
    on = run_fusion(biased, PipelineOptions())
    fit = on.pipeline.gyro_bias_fit
    assert on.pipeline.static is None and fit is not None
    assert np.abs(fit.b_g - b).max() < 0.005, fit.b_g  # the drive's own bias is ~0.002
    init_ns, first_vo_ns = on.pipeline.init_ns, on.pipeline.first_vo_ns
    assert init_ns is not None and first_vo_ns is not None
    assert fit.t_ns <= init_ns  # fitted over the alignment's window
    first = next(r for r in on.records if r.t_ns >= first_vo_ns)
    assert np.allclose(first.b_g, fit.b_g, atol=2e-3)
    off_options = PipelineOptions()
    off_options.init.gyro_bias_from_vo = False
    off = run_fusion(biased, off_options)
    assert off.pipeline.gyro_bias_fit is None
    plain = run_fusion(moving_drive, PipelineOptions())
    m_on, m_off, m_plain = metrics(on, biased), metrics(off, biased), metrics(plain, moving_drive)
    # with the fit, the biased gyro gives what the drive's own gives; from zero the VO's
    # orientations disagree with the gyro for seconds (measured NIS 0.13 -> 0.62)
    assert m_on["nis_mean"] == pytest.approx(m_plain["nis_mean"], rel=0.05)
    assert m_on["ate_se3_m"] == pytest.approx(m_plain["ate_se3_m"], rel=0.15)
    assert m_off["nis_mean"] > 3.0 * m_on["nis_mean"], (m_on["nis_mean"], m_off["nis_mean"])
    assert m_off["ate_se3_m"] > 1.1 * m_on["ate_se3_m"]
    assert m_on["sigma_coverage"] == 1.0
    # a standstill gives the bias itself: no fit
    assert run_fusion(sim_drive, PipelineOptions()).pipeline.gyro_bias_fit is None


def test_t_within_is_the_start_of_the_last_stretch_inside_the_band() -> None:
    from vio_ros.core.evaluation.fusion import _t_within

    t = np.arange(6, dtype=float)
    assert _t_within(t, np.array([0.1, 0.01, 0.06, 0.01, 0.01, 0.0]), 0.05) == 3.0
    assert _t_within(t, np.full(6, 0.01), 0.05) == 0.0  # inside from the start
    assert _t_within(t, np.array([0.0, 0, 0, 0, 0, 0.05]), 0.05) is None  # outside at the end


def test_the_innovation_split_uses_each_blocks_full_covariance() -> None:
    """NIS per 3-dof block with its correlations; per axis sqrt(mean r^2), sqrt R, sqrt(S - R)."""
    from vio_ros.core.pipeline import PipelineStats

    st = PipelineStats()
    assert st.innovation_summary()["nis_position_mean"] is None
    A = np.array([[1.0, 0.8, 0.0], [0.8, 1.0, 0.3], [0.0, 0.3, 2.0]])
    S = np.zeros((6, 6))
    S[:3, :3], S[3:, 3:] = A, 0.5 * A
    R = np.diag([0.25, 0.25, 0.25, 0.1, 0.1, 0.1])
    r1, r2 = np.array([0.5, -0.5, 1.0, 0.1, 0.2, -0.3]), np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    for r in (r1, r2):
        st.add_innovation(r, S, R)
    out = st.innovation_summary()
    nis = [float(r[:3] @ np.linalg.solve(A, r[:3])) for r in (r1, r2)]
    assert out["nis_position_mean"] == pytest.approx(np.mean(nis))
    nis_rot = [float(r[3:] @ np.linalg.solve(0.5 * A, r[3:])) for r in (r1, r2)]
    assert out["nis_rotation_mean"] == pytest.approx(np.mean(nis_rot))
    np.testing.assert_allclose(out["innovation_rms"], np.sqrt((r1**2 + r2**2) / 2))
    np.testing.assert_allclose(out["innovation_sqrt_R"], np.sqrt(np.diag(R)))
    np.testing.assert_allclose(out["innovation_sqrt_HPH"], np.sqrt(np.diag(S) - np.diag(R)))
