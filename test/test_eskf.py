"""
ESKF maths and behaviour.

Numerical Jacobians (H blocks and F), propagation against an analytic motion, delayed updates,
gating, and Monte-Carlo consistency (NEES) of the scale.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from vio_ros.core import measurement
from vio_ros.core import state as st
from vio_ros.core.eskf import Eskf, ImuSample
from vio_ros.core.evaluation.fusion import FusionInputs, metrics, run_fusion, true_scale
from vio_ros.core.geometry import (
    quat_exp,
    quat_multiply,
    quat_normalize,
    quat_to_rot,
    rot_to_quat,
    small_angle_error,
    so3_exp,
)
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import FilterOptions, ImuNoise, OptionsError, PipelineOptions
from vio_ros.core.state import Clone, NominalState
from vio_ros.tools.vio_demo import simulated_inputs

RNG = np.random.default_rng(7)


def random_state() -> NominalState:
    x = NominalState()
    x.p_WI = RNG.normal(size=3) * 3
    x.v_WI = RNG.normal(size=3)
    x.q_WI = quat_normalize(RNG.normal(size=4))
    x.b_a = RNG.normal(size=3) * 0.1
    x.b_g = RNG.normal(size=3) * 0.01
    x.s = float(np.log(2.7))
    x.q_VW = quat_normalize(RNG.normal(size=4))
    x.p_VW = RNG.normal(size=3) * 5
    x.q_IC = quat_normalize(RNG.normal(size=4))
    x.p_IC = RNG.normal(size=3) * 0.5
    return x


def predicted_error(x0: NominalState, dx: np.ndarray) -> np.ndarray:
    """Residual-convention difference of the prediction after injecting dx."""
    x1 = x0.copy()
    x1.inject(dx)
    p0, q0 = measurement.predict(x0)
    p1, q1 = measurement.predict(x1)
    return np.concatenate([p1 - p0, small_angle_error(q1, q0)])


BLOCKS = {"p": st.P, "theta": st.TH, "s": slice(st.S, st.S + 1), "theta_VW": st.TH_VW,
          "p_VW": st.P_VW, "theta_IC": st.TH_IC, "p_IC": st.P_IC, "v": st.V, "b_a": st.BA,
          "b_g": st.BG, "e_vo": st.E_VO, "e_th": st.E_TH}


@pytest.mark.parametrize("block", list(BLOCKS))
def test_measurement_jacobian_block_matches_numerical(block: str) -> None:
    x = random_state()
    H = measurement.jacobian(x)
    eps = 1e-6
    sl = BLOCKS[block]
    for i in range(sl.start, sl.stop):
        dx = np.zeros(st.N_ERR)
        dx[i] = eps
        num = (predicted_error(x, dx) - predicted_error(x, -dx)) / (2 * eps)
        np.testing.assert_allclose(H[:, i], num, atol=1e-6, rtol=1e-5,
                                   err_msg=f"column {i} ({block})")


def test_measurement_jacobian_with_an_orientation_error_matches_numerical() -> None:
    """With e_th away from zero every rotation row turns by Exp(e_th) and its own block is J_l."""
    x = random_state()
    x.e_th = np.array([0.04, -0.03, 0.05])
    x.e_vo = np.array([0.2, -0.1, 0.3])
    H = measurement.jacobian(x)
    eps = 1e-6
    num = np.zeros_like(H)
    for i in range(st.N_ERR):
        dx = np.zeros(st.N_ERR)
        dx[i] = eps
        num[:, i] = (predicted_error(x, dx) - predicted_error(x, -dx)) / (2 * eps)
    np.testing.assert_allclose(H, num, atol=1e-6, rtol=1e-5)
    assert np.abs(H[3:6, st.TH] - quat_to_rot(x.q_VW)).max() > 1e-3  # turned, not R_VW alone
    z_q = measurement.predict(x)[1]
    x.e_th = np.zeros(3)
    np.testing.assert_allclose(small_angle_error(z_q, measurement.predict(x)[1]),
                               [0.04, -0.03, 0.05], atol=1e-12)


def imu_error(x1: NominalState, x0: NominalState) -> np.ndarray:
    return np.concatenate([x1.p_WI - x0.p_WI, x1.v_WI - x0.v_WI,
                           small_angle_error(x1.q_WI, x0.q_WI), x1.b_a - x0.b_a,
                           x1.b_g - x0.b_g])


def test_transition_matrix_matches_numerical() -> None:
    """
    F of one 5 ms midpoint step against central differences of the nominal integration.

    F is first order in dt (plus the dt^2/2 position terms), so the omitted terms are O(dt^2): ~|a|
    dt^2 = 2.5e-4.
    """
    f = Eskf(FilterOptions(), ImuNoise())
    x = random_state()
    dt_ns = 5_000_000
    s0 = ImuSample(0, np.array([0.3, -0.2, 0.5]), np.array([1.0, 2.0, 9.0]))
    s1 = ImuSample(dt_ns, np.array([0.35, -0.1, 0.45]), np.array([1.2, 1.8, 9.3]))

    def step(x_in: NominalState) -> NominalState:
        f.initialize(s0, x_in, f.default_sigmas(0.1))
        f._integrate(s0, s1)
        return f.x.copy()

    ref = step(x)
    F = f._F.copy()  # the transition the filter used for this step
    eps = 1e-6
    F_num = np.zeros((15, 15))
    for i in range(15):
        dx = np.zeros(st.N_ERR)
        dx[i] = eps
        xp, xm = x.copy(), x.copy()
        xp.inject(dx)
        xm.inject(-dx)
        F_num[:, i] = (imu_error(step(xp), ref) - imu_error(step(xm), ref)) / (2 * eps)
    np.testing.assert_allclose(F, F_num, atol=5e-4)
    np.testing.assert_allclose(F[6:9, 12:15], F_num[6:9, 12:15], atol=5e-5)  # dth/dbg
    np.testing.assert_allclose(F[0:6, 0:6], F_num[0:6, 0:6], atol=1e-9)  # dp/dv, identities
    # p and v against attitude and accelerometer bias: exact up to the differences' own error.
    # dp/dtheta and dp/db_a are only ~|a| dt^2 / 2 (9e-5, 1e-5): the 5e-4 above would pass
    # with them zeroed
    np.testing.assert_allclose(F[0:6, 6:12], F_num[0:6, 6:12], rtol=0, atol=1e-8)
    # and the blocks that matter are far from zero, so the comparison is not vacuous
    assert np.abs(F[3:6, 6:9]).max() > 0.01 and np.abs(F[6:9, 12:15]).max() > 0.003
    assert np.abs(F[0:3, 6:9]).max() > 5e-5 and np.abs(F[0:3, 9:12]).max() > 5e-6


def test_propagation_reproduces_analytic_motion() -> None:
    """Constant body rate and constant world acceleration: p = p0 + v0 t + a t^2 / 2."""
    g_W = np.array([0.0, 0.0, -9.81])
    a_W = np.array([0.5, -0.3, 0.2])
    w_I = np.array([0.1, -0.05, 0.3])
    f = Eskf(FilterOptions(), ImuNoise())
    x = NominalState()
    x.v_WI = np.array([2.0, 1.0, 0.0])
    q0 = x.q_WI.copy()

    def sample(k: int) -> ImuSample:
        t = k * 0.005
        R = quat_to_rot(q0) @ so3_exp(w_I * t)
        return ImuSample(k * 5_000_000, w_I.copy(), R.T @ (a_W - g_W))

    f.initialize(sample(0), x, f.default_sigmas(0.1))
    for k in range(1, 401):
        f.propagate(sample(k))
    T = 2.0
    np.testing.assert_allclose(f.x.p_WI, x.v_WI * T + 0.5 * a_W * T * T, atol=2e-4)
    np.testing.assert_allclose(f.x.v_WI, x.v_WI + a_W * T, atol=2e-4)
    q_true = quat_multiply(q0, quat_exp(w_I * T))
    assert np.linalg.norm(small_angle_error(f.x.q_WI, q_true)) < 1e-9


def _filter_with_motion(options: FilterOptions | None = None) -> tuple[Eskf, list[ImuSample]]:
    f = Eskf(options or FilterOptions(), ImuNoise())
    x = NominalState()
    x.v_WI = np.array([1.0, 0.0, 0.0])
    samples = [ImuSample(k * 5_000_000, np.array([0.0, 0.0, 0.1]),
                         np.array([0.2, 0.0, 9.81])) for k in range(200)]
    f.initialize(samples[0], x, f.default_sigmas(0.2))
    return f, samples


def test_delayed_update_equals_in_order_update() -> None:
    f_a, samples = _filter_with_motion()
    f_b = copy.deepcopy(f_a)
    z = PoseMeasurement(samples[100].t_ns + 2_000_000, np.array([0.52, 0.01, 0.0]),
                        np.array([1.0, 0.0, 0.0, 0.0]))
    # a: in order (the update is applied as soon as the IMU passed its stamp)
    for s in samples[1:]:
        f_a.propagate(s)
        if s.t_ns == samples[101].t_ns:
            ra = f_a.update_pose(z)
    # b: the pose arrives 60 samples late
    for s in samples[1:]:
        f_b.propagate(s)
        if s.t_ns == samples[161].t_ns:
            rb = f_b.update_pose(z)
    assert ra.accepted and rb.accepted
    np.testing.assert_allclose(ra.r, rb.r, atol=1e-12)
    np.testing.assert_allclose(f_a.x.p_WI, f_b.x.p_WI, atol=1e-12)
    np.testing.assert_allclose(f_a.P, f_b.P, atol=1e-12)


def test_a_delayed_update_keeps_changes_made_after_initialize() -> None:
    """
    Anchoring and initial correlations set after initialize survive a rewind to a snapshot.

    (The first snapshot used to be taken inside initialize: a delayed pose then rewound to a
    state without the anchor and the lambda-v correlation.)
    """
    f, samples = _filter_with_motion()
    k = list(f.active).index(st.S)
    f.P[3, k] = f.P[k, 3] = -0.5 * np.sqrt(f.P[3, 3] * f.P[k, k])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    f.anchor(PoseMeasurement(samples[0].t_ns, np.array([5.0, -2.0, 1.0]), q))
    for s in samples[1:20]:
        f.propagate(s)
    p_pred, q_pred = measurement.predict(f.x)
    early = samples[10].t_ns  # older than the newest IMU sample: applied by rewinding
    r = f.update_pose(PoseMeasurement(early, p_pred, q_pred))
    assert r.accepted and np.linalg.norm(r.r[:3]) < 0.5, r.r  # the anchor at (5, -2, 1) held
    assert f.P[3, k] < 0.0  # the correlation was not reset


def test_too_old_and_future_measurements_are_rejected_and_counted() -> None:
    f, samples = _filter_with_motion()
    for s in samples[1:]:
        f.propagate(s)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    assert f.update_pose(PoseMeasurement(samples[-1].t_ns + 1, np.zeros(3), q)).reason \
        == "future"
    f.options.buffer_duration_s = 0.1
    for k in range(200, 260):
        f.propagate(ImuSample(k * 5_000_000, samples[0].w, samples[0].a))
    assert f.update_pose(PoseMeasurement(samples[1].t_ns, np.zeros(3), q)).reason == "too_old"
    assert f.rejected == 2
    # the bound: buffer_duration_s back, and at most one snapshot interval (20 samples, 0.1 s)
    # more; a pose 0.21 s old is past both, one 0.05 s old is applied
    t_now = f.t_ns
    assert t_now is not None
    assert f.update_pose(PoseMeasurement(t_now - 210_000_000, np.zeros(3), q)).reason \
        == "too_old"
    p_pred, q_pred = measurement.predict(f.x)
    assert f.update_pose(PoseMeasurement(t_now - 50_000_000, p_pred, q_pred)).accepted


def test_nis_gate_rejects_a_spike() -> None:
    f, samples = _filter_with_motion()
    for s in samples[1:51]:
        f.propagate(s)
    x = f.x
    p_pred, q_pred = measurement.predict(x)
    ok = f.update_pose(PoseMeasurement(samples[50].t_ns, p_pred + 0.01, q_pred))
    assert ok.accepted and ok.nis < 22.46
    for s in samples[51:60]:
        f.propagate(s)
    p_pred, q_pred = measurement.predict(f.x)
    spike = f.update_pose(PoseMeasurement(samples[59].t_ns, p_pred + 5.0, q_pred))
    assert not spike.accepted and spike.reason == "gated" and spike.nis > 22.46
    assert f.rejected == 1 and f.consecutive_rejections == 1


def _monte_carlo_scale(options: PipelineOptions) -> tuple[list[float], list[float]]:
    """
    Return the NEES of s at the end and the mean NIS of 20 seeded simulated drives.

    Each drive gets a configured lambda0 drawn from N(ln lambda, 0.1) (the filter's sigma_s0).
    """
    rng = np.random.default_rng(5)
    nees, nis = [], []
    for seed in range(20):
        inputs = simulated_inputs(25.0, 1.7, 100 + seed)
        assert inputs.gt is not None
        lam = true_scale(inputs.vo, inputs.gt, inputs.camera)
        run_options = copy.deepcopy(options)
        run_options.init.initial_scale = lam * float(np.exp(rng.normal(0.0, 0.1)))
        result = run_fusion(inputs, run_options)
        r = result.records[-1]
        nees.append(float((np.log(r.scale) - np.log(lam)) ** 2 / (r.sigma[st.S] ** 2)))
        stats = result.pipeline.stats
        assert stats.nis_mean is not None
        nis.append(stats.nis_mean)
    return nees, nis


def test_scale_nees_is_not_over_confident_over_monte_carlo_runs() -> None:
    """
    Check the scale's NEES over 20 seeded simulated drives.

    Noisy MEMS IMU with biases, noisy VO, known lambda, the initial error drawn from the
    filter's prior (sigma_s0), default options: the mean NEES of s
    at the end must not exceed that of a 1-dof chi-square (95 % upper bound of the mean of 20
    draws: 1.71), i.e. the true lambda sits inside the filter's own uncertainty.
    """
    options = PipelineOptions()
    options.filter.sigma_s0 = 0.1
    nees, _ = _monte_carlo_scale(options)
    mean = float(np.mean(nees))
    assert mean < 1.71, f"scale NEES {mean:.2f} (values {np.round(nees, 2)})"
    assert max(nees) < 9.0  # no run with the truth outside 3 sigma


def test_scale_nees_and_nis_are_consistent_both_ways_with_the_true_noise_model() -> None:
    """
    With the simulation's own noise (no inflation) the filter is consistent from both sides.

    20 seeded drives as above, the filter given the simulated IMU densities (inflation 1) and
    VO noise (0.02 m, 0.003 rad), the iterated update: the mean NEES of s at the end lies in
    the two-sided 95 % band of the mean of 20 1-dof chi-square draws, [0.48, 1.71] (measured
    1.09; the default options give 0.026, their noise being sized for real VOs), and the mean
    NIS (6 dof) in [3, 12] (measured 4.5). With one linearisation the same filter diverges in
    some runs (lambda halves within 0.3 s of the start: NEES 310).
    """
    options = PipelineOptions()
    f = options.filter
    f.sigma_s0, f.imu_noise_inflation, f.vo_sigma_p, f.vo_sigma_theta = 0.1, 1.0, 0.02, 0.003
    f.update_iterations = 5
    nees, nis = _monte_carlo_scale(options)
    assert 0.48 < float(np.mean(nees)) < 1.71, np.round(nees, 2)
    assert 3.0 < float(np.mean(nis)) < 12.0, np.round(nis, 2)


def _innovation_split(**filter_options: float) -> dict[str, Any]:
    """metrics.json's innovation keys for one simulated drive (lambda0 5 % off)."""
    options = PipelineOptions()
    for k, v in filter_options.items():
        setattr(options.filter, k, v)
    inputs = simulated_inputs(25.0, 1.7, 101)
    assert inputs.gt is not None
    options.init.initial_scale = 1.05 * true_scale(inputs.vo, inputs.gt, inputs.camera)
    m = metrics(run_fusion(inputs, options), inputs)
    return {k: m[k] for k in ("nis_mean", "nis_position_mean", "nis_rotation_mean",
                              "innovation_rms", "innovation_sqrt_R", "innovation_sqrt_HPH")}


def test_the_innovation_split_says_which_part_of_s_is_off() -> None:
    """
    The NIS per block and S split into the residuals, R and H P H^T (metrics.json).

    With the simulation's own noise (0.02 m x lambda, 0.003 rad) the rotation block's NIS is
    near its 3 dof (measured 3.18) and R is what was set; with the defaults (0.1 m, 0.05 rad)
    the rotation residuals are a fifteenth of R and the NIS tiny. A scale walk 200 times
    smaller shrinks the position's H P H^T (0.085 -> 0.053 VO units on x and z: the walk acts
    about the pivot, 25 s of driving behind), R unchanged.
    """
    true = _innovation_split(imu_noise_inflation=1.0, vo_sigma_p=0.02, vo_sigma_theta=0.003,
                             update_iterations=5)
    np.testing.assert_allclose(true["innovation_sqrt_R"][3:], 0.003, rtol=1e-9)
    # the position's is 0.02 m x the filter's lambda (1.7, above it in the start's transient)
    assert 0.034 <= min(true["innovation_sqrt_R"][:3]) < 0.05
    np.testing.assert_allclose(true["innovation_rms"][3:], 0.003, rtol=0.2)
    assert 2.0 < true["nis_rotation_mean"] < 4.5
    assert 0.5 < true["nis_position_mean"] < true["nis_mean"]
    default = _innovation_split()
    assert max(default["innovation_rms"][3:]) < 0.1 * min(default["innovation_sqrt_R"][3:])
    assert default["nis_rotation_mean"] < 0.05 and default["nis_mean"] < 0.3
    calm = _innovation_split(imu_noise_inflation=1.0, vo_sigma_p=0.02, vo_sigma_theta=0.003,
                             update_iterations=5, scale_random_walk=1e-5)
    hph = {k: float(np.linalg.norm(v["innovation_sqrt_HPH"][:3])) for k, v in
           (("true", true), ("calm", calm))}
    assert hph["calm"] < 0.75 * hph["true"]  # measured 0.089 against 0.136 (norm over x, y, z)
    np.testing.assert_allclose(calm["innovation_sqrt_R"], true["innovation_sqrt_R"], rtol=0.01)


def test_the_iterated_update_equals_the_ekf_for_a_linear_step_and_reaches_the_map() -> None:
    """One update 10 m from the pivot with lambda 40 % off: the iterations land near the truth."""
    def one_update(iterations: int, ds: float) -> float:
        o = FilterOptions(vo_sigma_p=0.02, vo_sigma_theta=0.003, update_iterations=iterations,
                          nis_gate_probability=0.0)
        f = Eskf(o, ImuNoise())
        x = NominalState()
        x.s = math.log(1.7)
        f.initialize(ImuSample(0, np.zeros(3), np.array([0.0, 0.0, 9.81])), x,
                     f.default_sigmas(0.5))
        z0_p, z0_q = measurement.predict(f.x)
        f.anchor(PoseMeasurement(0, z0_p, z0_q))
        f.propagate(ImuSample(10_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81])))
        truth = f.x.copy()
        truth.p_WI = truth.p_WI + np.array([10.0, 0.0, 0.0])
        z_p, z_q = measurement.predict(truth)  # the true state's exact measurement
        f.x.p_WI = truth.p_WI + np.array([0.05, 0.0, 0.0])  # the filter 5 cm off, ...
        f.x.s = truth.s + ds  # ... and lambda off by ds in log
        f.P[0:3, 0:3] = np.eye(3) * 0.1**2
        f.restart_history()
        assert f.update_pose(PoseMeasurement(10_000_000, z_p, z_q)).accepted
        return abs(f.x.s - truth.s)

    # lambda right, 5 cm off: nearly linear, the two agree
    assert one_update(5, 0.0) == pytest.approx(one_update(1, 0.0), rel=0.01)
    # lambda 40 % off: one linearisation of exp(s) misses; the iterations do not
    far_1, far_5 = one_update(1, math.log(1.4)), one_update(5, math.log(1.4))
    assert far_5 < 0.25 * far_1, (far_1, far_5)
    with pytest.raises(OptionsError, match="update_iterations"):
        FilterOptions(update_iterations=0).validate()


def _poses_along(f: Eskf, samples: list[ImuSample], every: int) -> dict[int, PoseMeasurement]:
    """Poses predicted by a copy of ``f`` propagated through ``samples`` (noise-free), by index."""
    g = copy.deepcopy(f)
    out = {}
    rng = np.random.default_rng(5)
    for k, s in enumerate(samples[1:], start=1):
        g.propagate(s)
        if k % every == 0:
            p, q = measurement.predict(g.x)
            out[k] = PoseMeasurement(s.t_ns, p + rng.normal(0, 0.02, 3), q)
    return out


def _run(f: Eskf, samples: list[ImuSample], poses: dict[int, PoseMeasurement],
         late: dict[int, int]) -> list[np.ndarray]:
    """Feed the IMU; pose k arrives ``late[k]`` samples after its stamp. Returns residuals."""
    arrive: dict[int, list[int]] = {}
    for k in poses:
        arrive.setdefault(k + late.get(k, 0), []).append(k)
    res = []
    for j, s in enumerate(samples[1:], start=1):
        f.propagate(s)
        for k in arrive.get(j, []):
            r = f.update_pose(poses[k])
            assert r.accepted, r.reason
            res.append(r.r)
    return res


def _check_interleaved_equals_in_order(f: Eskf, samples: list[ImuSample], seed: int,
                                       pinned: dict[int, int]) -> None:
    """50 Hz poses, each 0 ("now") to 3 samples late (``pinned`` fixed): same as in order."""
    poses = _poses_along(f, samples, 4)  # 50 Hz poses on 200 Hz IMU
    ref = copy.deepcopy(f)
    rng = np.random.default_rng(seed)
    late = {k: int(rng.integers(0, 4)) for k in poses}
    late.update(pinned)
    r_ref = _run(ref, samples, poses, {})
    r_mix = _run(f, samples, poses, late)
    assert sum(v == 0 for v in late.values()) >= 5 and sum(v > 0 for v in late.values()) >= 5
    np.testing.assert_allclose(np.array(r_mix), np.array(r_ref), atol=1e-9)
    np.testing.assert_allclose(f.x.p_WI, ref.x.p_WI, atol=1e-9)
    np.testing.assert_allclose(f.P, ref.P, atol=1e-12)
    assert f.updates == ref.updates == len(poses)


def test_now_and_delayed_updates_interleaved_equal_the_in_order_filter() -> None:
    """A pose at the filter's time and a later, delayed one: neither update is lost."""
    f, samples = _filter_with_motion()
    # the minimal case: 100 now, 104 three samples late
    _check_interleaved_equals_in_order(f, samples, 2, {100: 0, 104: 3})


def test_out_of_order_and_duplicate_poses_are_rejected_and_counted() -> None:
    f, samples = _filter_with_motion()
    poses = _poses_along(f, samples, 10)
    for s in samples[1:61]:
        f.propagate(s)
    assert f.update_pose(poses[60]).accepted
    sigma_one = f.sigma().copy()
    dup = f.update_pose(poses[60])
    older = f.update_pose(poses[50])  # newer then older
    assert dup.reason == "out_of_order" and older.reason == "out_of_order"
    assert f.updates == 1 and f.rejected == 2
    np.testing.assert_allclose(f.sigma(), sigma_one)  # sigma is that of one update


@pytest.mark.parametrize("new_map", [True, False])
def test_a_delayed_reanchor_anchors_at_the_poses_stamp(new_map: bool) -> None:
    """
    The anchor is the state at the pose's stamp, as a delayed update would use.

    (It used to take the current state: a pose 40 ms late on a body moving at 1 m/s put the new
    map's origin 4 cm off.) A delayed re-anchor equals one made in order.
    """
    f_a, samples = _filter_with_motion()
    f_a.consecutive_rejections = 3
    k = list(f_a.active).index(st.S)
    f_a.P[3, k] = f_a.P[k, 3] = 0.5 * np.sqrt(f_a.P[3, 3] * f_a.P[k, k])  # a lambda-v link
    f_b = copy.deepcopy(f_a)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    z = PoseMeasurement(samples[100].t_ns, np.array([7.0, 3.0, -1.0]), q, map_id=1)
    for s in samples[1:101]:
        f_a.propagate(s)
    f_a.reanchor(z, new_map=new_map, sigma_s=0.1, scale=2.0)
    assert f_a.consecutive_rejections == 0
    if new_map:  # the new map's measured lambda: its own error, sigma_s, no links
        assert f_a.P[k, k] == pytest.approx(0.01)
        assert np.count_nonzero(f_a.P[k]) == 1 and np.count_nonzero(f_a.P[:, k]) == 1
    else:  # opened to sigma_s, the links kept
        assert f_a.P[k, k] >= 0.01 and f_a.P[3, k] != 0.0
    p_pred, _ = measurement.predict(f_a.x)  # in order: the state at the stamp predicts z
    np.testing.assert_allclose(p_pred, z.p_VC, atol=1e-12)
    for s in samples[101:]:
        f_a.propagate(s)
    for s in samples[1:109]:  # 8 samples (40 ms) late
        f_b.propagate(s)
    f_b.reanchor(z, new_map=new_map, sigma_s=0.1, scale=2.0)
    for s in samples[109:]:
        f_b.propagate(s)
    np.testing.assert_allclose(f_b.x.p_VW, f_a.x.p_VW, atol=1e-12)
    np.testing.assert_allclose(f_b.x.p_pivot, f_a.x.p_pivot, atol=1e-12)
    np.testing.assert_allclose(f_b.x.q_VW, f_a.x.q_VW, atol=1e-12)
    np.testing.assert_allclose(f_b.P, f_a.P, atol=1e-12)
    assert f_b.scale == pytest.approx(2.0) and f_b.last_pose_ns == z.t_ns


def test_a_new_map_keeps_the_camera_extrinsics_covariance() -> None:
    """Re-anchoring for a new map resets the V frame's rows, not q_IC's or p_IC's."""
    o = FilterOptions()
    o.estimate_cam_rotation = o.estimate_cam_position = True
    f = Eskf(o, ImuNoise())
    x = NominalState()
    x.v_WI = np.array([1.0, 0.0, 0.0])
    samples = [ImuSample(k * 5_000_000, np.array([0.0, 0.0, 0.1]), np.array([0.2, 0.0, 9.81]))
               for k in range(60)]
    f.initialize(samples[0], x, f.default_sigmas(0.2))
    for s in samples[1:]:
        f.propagate(s)
    act = list(f.active)
    ic = [act.index(d) for d in range(st.TH_IC.start, st.P_IC.stop)]
    vw = [act.index(d) for d in range(st.TH_VW.start, st.P_VW.stop) if d in act]
    f.P[np.ix_(ic, ic)] += 0.3 * np.eye(len(ic)) * 1e-4  # something learnt about them
    before = f.P[np.ix_(ic, ic)].copy()
    f.reanchor(PoseMeasurement(samples[-1].t_ns, np.zeros(3), np.array([1.0, 0, 0, 0])))
    np.testing.assert_allclose(f.P[np.ix_(ic, ic)], before, atol=1e-15)
    sig = f.default_sigmas(1.0)
    for i in vw:
        assert f.P[i, i] == pytest.approx(sig[act[i]] ** 2)  # as at the filter start
        assert np.count_nonzero(f.P[i, :]) == 1
    assert f.P[act.index(st.P_VW.start), act.index(st.P_VW.start)] < 1e-10  # not a radian


def _wandering_vo(inputs: FusionInputs, sigma: float, tau_s: float,
                  seed: int) -> tuple[FusionInputs, NDArray[np.float64]]:
    """Return the VO with its unit wandering as exp(w(t)), w first-order Gauss-Markov."""
    import dataclasses

    from vio_ros.core.trajectory import Trajectory

    vo = inputs.vo
    rng = np.random.default_rng(seed)
    t = vo.t_ns * 1e-9
    w = np.zeros(len(t))
    for k in range(1, len(t)):
        phi = math.exp(-(t[k] - t[k - 1]) / tau_s)
        w[k] = phi * w[k - 1] + sigma * math.sqrt(1.0 - phi**2) * rng.normal()
    unit = np.exp(w)
    p = vo.p.copy()
    p[1:] = vo.p[0] + np.cumsum(np.diff(vo.p, axis=0) * unit[1:, None], axis=0)
    return dataclasses.replace(inputs, vo=Trajectory(vo.t_ns.copy(), p, vo.q.copy())), unit


def test_the_unit_wander_model_keeps_lambda_honest_for_a_wandering_vo() -> None:
    """
    A VO whose unit wanders (3 %, 20 s): lambda's 3 sigma covers the unit it has at each pose.

    Without the model lambda is a random walk whose sigma shrinks below the wander (measured
    NEES 4.1-6.8, coverage 0.71-0.84 over 3 seeds); with it NEES 1.0-1.8, coverage >= 0.99.
    """
    inputs, unit = _wandering_vo(simulated_inputs(150.0, 2.5, 2), 0.03, 20.0, 2)
    nees = {}
    for sigma in (0.0, 0.03):
        o = PipelineOptions()
        o.filter.scale_wander_sigma, o.filter.scale_wander_tau_s = sigma, 20.0
        recs = [r for r in run_fusion(inputs, o).records if not r.replayed]
        t = np.array([r.t_ns for r in recs])
        truth = 2.5 * np.interp(t, inputs.vo.t_ns, unit)
        z = (np.array([r.scale for r in recs]) - truth) / np.array([r.scale_sigma
                                                                    for r in recs])
        nees[sigma] = float(np.mean(z**2))
        if sigma > 0.0:
            assert np.mean(np.abs(z) <= 3.0) >= 0.95
            assert np.all(np.abs(np.array([r.scale for r in recs[-50:]]) / truth[-50:] - 1)
                          < 0.05)
    assert nees[0.03] < 2.5 < nees[0.0]


def test_the_unit_wander_model_is_gauss_markov_between_updates() -> None:
    """Without updates s relaxes to m as exp(-t/tau), and var(s - m) to sigma_w^2."""
    o = FilterOptions(scale_wander_sigma=0.02, scale_wander_tau_s=10.0, scale_random_walk=0.0)
    f = Eskf(o, ImuNoise())
    x = NominalState()
    x.s = 0.1
    f.initialize(ImuSample(0, np.zeros(3), np.array([0.0, 0.0, 9.81])), x,
                 f.default_sigmas(0.05))
    x0 = f.x.copy()
    assert x0.m == pytest.approx(0.1)
    f.x.s = 0.2  # a wander of +0.1 about m
    P = f.P
    im = list(f.active).index(st.M)
    assert P[15, 15] == pytest.approx(0.05**2 + 0.02**2) and P[im, im] == pytest.approx(0.05**2)
    for k in range(1, 2001):  # 20 s at 100 Hz
        f.propagate(ImuSample(k * 10_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81])))
    assert f.x.s - f.x.m == pytest.approx(0.1 * math.exp(-2.0), rel=1e-6)
    d = np.zeros(len(f.active))
    d[15], d[im] = 1.0, -1.0
    var_w = float(d @ f.P @ d)  # var(s - m): from 0.02^2 towards 0.02^2 (stationary)
    assert var_w == pytest.approx(0.02**2, rel=1e-2)
    assert f.P[im, im] == pytest.approx(0.05**2)  # m does not walk (random walk 0 here)
    mean, sigma = f.mean_scale() or (0.0, 0.0)  # what the node's diagnostics report
    assert mean == pytest.approx(math.exp(0.1)) and sigma == pytest.approx(mean * 0.05)
    assert Eskf(FilterOptions(), ImuNoise()).mean_scale() is None  # the model off


def test_the_vo_unit_wander_is_measured_from_a_run_with_truth() -> None:
    """scale_diagnostics estimates the wander's std and time constant from the local unit."""
    from vio_ros.core.evaluation.fusion import scale_diagnostics, unit_wander

    base = simulated_inputs(150.0, 2.5, 2)
    wander, _ = _wandering_vo(base, 0.03, 20.0, 2)
    got = {}
    for name, inp in (("still", base), ("wander", wander)):
        r = run_fusion(inp, PipelineOptions())
        assert inp.gt is not None and r.pipeline.init_ns is not None
        got[name] = scale_diagnostics(r.records, inp.vo, inp.gt, inp.camera, r.pipeline.init_ns)
    # smoothed by the +-10 s fit, so below the 3 % it was made with, and far above none
    assert 0.01 < got["wander"]["vo_unit_wander_sigma"] < 0.03
    assert got["still"]["vo_unit_wander_sigma"] < 0.3 * got["wander"]["vo_unit_wander_sigma"]
    assert 5.0 <= got["wander"]["vo_unit_wander_tau_s"] <= 40.0
    # the estimator itself, on an exact Gauss-Markov series (1 s steps)
    rng = np.random.default_rng(0)
    w = np.zeros(4000)
    phi = math.exp(-1.0 / 15.0)
    for k in range(1, len(w)):
        w[k] = phi * w[k - 1] + 0.02 * math.sqrt(1 - phi**2) * rng.normal()
    est = unit_wander(w)
    assert est["vo_unit_wander_sigma"] == pytest.approx(0.02, rel=0.15)
    assert est["vo_unit_wander_tau_s"] == pytest.approx(15.0, rel=0.3)
    assert unit_wander(w[:10]) == {"vo_unit_wander_sigma": None, "vo_unit_wander_tau_s": None}


# ---------------------------------------------------------------------- relative updates
def _increment_of(x: NominalState, c: Clone, t_ns: int) -> PoseMeasurement:
    """Return the VO pose at ``t_ns`` after clone ``c`` that ``x`` predicts exactly."""
    R_IC = quat_to_rot(x.q_IC)
    R_WC, R_WCc = quat_to_rot(x.q_WI) @ R_IC, quat_to_rot(c.q_WI) @ R_IC
    d = (x.p_WI + quat_to_rot(x.q_WI) @ x.p_IC) - (c.p_WI + quat_to_rot(c.q_WI) @ x.p_IC)
    R_VCc = quat_to_rot(c.q_VC)
    b_dt = x.b_vo * ((t_ns - c.t_ns) * 1e-9)
    return PoseMeasurement(t_ns, c.p_VC + R_VCc @ (x.scale * (R_WCc.T @ d + b_dt)),
                           rot_to_quat(R_VCc @ R_WCc.T @ R_WC))


def test_relative_jacobians_match_numerical() -> None:
    """The increment's Jacobians on the state (p, v, th, b_a, b_g, s, b_vo) and the clone."""
    x = random_state()
    x.b_vo = RNG.normal(size=3) * 0.2
    c = Clone(RNG.normal(size=3) * 3, quat_normalize(RNG.normal(size=4)), RNG.normal(size=3),
              quat_normalize(RNG.normal(size=4)), 1_000_000_000)
    z = _increment_of(x, c, 1_100_000_000)  # 0.1 s later
    assert np.abs(measurement.relative_residual(x, c, z)).max() < 1e-12
    H, Hc = measurement.relative_jacobian(x, c, z.t_ns)
    eps = 1e-6
    for i in [*range(16), *range(st.B_VO.start, st.B_VO.stop)]:
        dx = np.zeros(st.N_ERR)
        dx[i] = eps
        xp, xm = x.copy(), x.copy()
        xp.inject(dx)
        xm.inject(-dx)
        num = -(measurement.relative_residual(xp, c, z)
                - measurement.relative_residual(xm, c, z)) / (2 * eps)
        np.testing.assert_allclose(H[:, i], num, atol=1e-6, rtol=1e-5, err_msg=f"column {i}")
    assert np.all(H[:, 16:st.B_VO.start] == 0.0)  # the vision frame does not enter it
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        num = -(measurement.relative_residual(x, c.injected(d), z)
                - measurement.relative_residual(x, c.injected(-d), z)) / (2 * eps)
        np.testing.assert_allclose(Hc[:, i], num, atol=1e-6, rtol=1e-5, err_msg=f"clone {i}")


def _relative_filter() -> tuple[Eskf, list[ImuSample]]:
    # poses with 0.02 noise each: increments with 0.028
    f, samples = _filter_with_motion(FilterOptions(vo_relative=True, vo_increment_sigma_p=0.04))
    p, q = measurement.predict(f.x)
    f.anchor(PoseMeasurement(samples[0].t_ns, p, q))  # the first clone
    return f, samples


def test_relative_now_and_delayed_updates_interleaved_equal_the_in_order_filter() -> None:
    """With clones in the state, a rewind still finds the clone of the pose before it."""
    f, samples = _relative_filter()
    assert f.P.shape == (len(f.active) + 6,) * 2 and f.x.clone is not None
    _check_interleaved_equals_in_order(f, samples, 3, {})


def test_relative_updates_do_not_see_the_vo_frame_or_its_drift() -> None:
    """
    Increments are blind to where V is and to what the VO accumulated before the last pose.

    The same poses moved by any rotation and offset of V give the same filter; a VO that
    jumped (its map shifted by 0.5 units at one pose) costs one gated increment, and the next
    ones are taken as if nothing had happened.
    """
    f, samples = _relative_filter()
    poses = _poses_along(f, samples, 4)
    Q, t = so3_exp(np.array([0.3, -1.2, 0.7])), np.array([4.0, -3.0, 2.0])
    q_Q = rot_to_quat(Q)
    moved = {k: PoseMeasurement(z.t_ns, Q @ z.p_VC + t, quat_multiply(q_Q, z.q_VC))
             for k, z in poses.items()}
    g = copy.deepcopy(f)
    p0, q0 = measurement.predict(f.x)
    g.anchor(PoseMeasurement(samples[0].t_ns, Q @ p0 + t, quat_multiply(q_Q, q0)))
    _run(f, samples, poses, {})
    _run(g, samples, moved, {})
    np.testing.assert_allclose(g.x.p_WI, f.x.p_WI, atol=1e-9)
    np.testing.assert_allclose(g.P, f.P, atol=1e-12)
    h, _ = _relative_filter()
    jump = min(k for k in poses if k > 100)
    shifted = {k: PoseMeasurement(z.t_ns, z.p_VC + (0.5 if k >= jump else 0.0), z.q_VC)
               for k, z in poses.items()}
    for s in samples[1:]:
        h.propagate(s)
        k = samples.index(s)
        if k in shifted:
            r = h.update_pose(shifted[k])
            assert r.accepted == (k != jump), (k, r.reason, r.nis)
    assert abs(h.scale - f.scale) < 0.01 * f.scale


def test_the_vo_velocity_error_is_gauss_markov_between_updates() -> None:
    """b_vo decays as exp(-dt / tau) and its variance stays at sigma^2 once stationary."""
    o = FilterOptions(vo_relative=True, vo_increment_bias_sigma=0.1, vo_increment_bias_tau_s=0.5)
    f = Eskf(o, ImuNoise())
    x = NominalState()
    x.b_vo = np.array([0.2, -0.1, 0.05])
    s0 = ImuSample(0, np.zeros(3), np.array([0.0, 0.0, 9.81]))
    f.initialize(s0, x, f.default_sigmas(0.1))
    rows = [list(f.active).index(i) for i in range(st.B_VO.start, st.B_VO.stop)]
    assert f.P[rows[0], rows[0]] == pytest.approx(0.1**2)  # starts stationary
    for k in range(1, 201):  # 1 s
        f.propagate(ImuSample(k * 5_000_000, s0.w, s0.a))
    np.testing.assert_allclose(f.x.b_vo, x.b_vo * math.exp(-1.0 / 0.5), rtol=1e-9)
    np.testing.assert_allclose(np.diag(f.P)[rows], 0.1**2, rtol=1e-2)
    assert f.sigma()[st.B_VO] == pytest.approx([0.1] * 3, rel=1e-2)


def test_poses_applied_with_lambda_held_move_the_position_not_lambda() -> None:
    """With vo_relative_with_poses a pose's offset pulls p (and p_VW) but leaves s alone."""
    o = FilterOptions(vo_relative=True, vo_relative_with_poses=True)
    f = Eskf(o, ImuNoise())
    x = NominalState()
    x.v_WI = np.array([1.0, 0.0, 0.0])
    s0 = ImuSample(0, np.zeros(3), np.array([0.0, 0.0, 9.81]))
    f.initialize(s0, x, f.default_sigmas(0.2))
    assert st.P_VW.start in f.active  # the vision frame is estimated again
    p, q = measurement.predict(f.x)
    f.anchor(PoseMeasurement(0, p, q))
    for k in range(1, 41):
        f.propagate(ImuSample(k * 5_000_000, s0.w, s0.a))
    p, q = measurement.predict(f.x)
    s_before, p_before = f.x.s, f.x.p_WI.copy()
    f._pose_holding_scale(PoseMeasurement(40 * 5_000_000, p + np.array([0.3, 0.0, 0.0]), q))
    assert f.x.s == s_before
    assert f.x.p_WI[0] - p_before[0] > 0.01  # pulled towards the pose


def test_a_relative_filter_that_gates_every_increment_recovers_after_the_reanchor() -> None:
    """
    A wrong velocity gates every increment; after the re-anchor the next one is taken ungated.

    (Re-cloning alone leaves the velocity wrong: EuRoC V1_02 from 5 s with 5 mm increments
    took no update at all and ended 3.5 % off.) Emulates the pipeline's rule: five gated in a
    row re-anchor the position.
    """
    o = FilterOptions(vo_relative=True, vo_increment_sigma_p=0.002, vo_increment_sigma_theta=1e-3)
    f = Eskf(o, ImuNoise())
    truth = NominalState()
    truth.v_WI = np.array([2.0, 0.0, 0.0])
    x = truth.copy()
    x.v_WI = np.array([2.0, 1.0, 0.0])  # 1 m/s off sideways (lambda cannot explain it)
    samples = [ImuSample(k * 5_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81]))
               for k in range(401)]
    f.initialize(samples[0], x, f.default_sigmas(0.05, 0.05))
    f.anchor(PoseMeasurement(0, *measurement.predict(truth)))
    g = Eskf(FilterOptions(), ImuNoise())  # the truth, propagated without updates
    g.initialize(samples[0], truth, g.default_sigmas(0.05))
    accepted = []
    for k, s in enumerate(samples[1:], start=1):
        f.propagate(s)
        g.propagate(s)
        if k % 10 == 0:  # 20 Hz poses
            r = f.update_pose(PoseMeasurement(s.t_ns, *measurement.predict(g.x)))
            accepted.append(r.accepted)
            if f.consecutive_rejections >= o.max_consecutive_rejections:
                f.reanchor(PoseMeasurement(s.t_ns, *measurement.predict(g.x)), new_map=False)
    assert not any(accepted[:5]) and all(accepted[6:]), accepted
    assert np.linalg.norm(f.x.v_WI - truth.v_WI) < 0.2  # from 1 m/s, and falling


def test_an_increments_noise_grows_with_its_step() -> None:
    """vo_increment_sigma_rel adds that share of the step (VO units) in quadrature."""
    o = FilterOptions(vo_relative=True, vo_increment_sigma_p=0.003, vo_increment_sigma_rel=0.05)
    f, _ = _relative_filter()
    f.options = o
    f.x.s = math.log(2.0)
    assert f.x.clone is not None
    step = np.array([0.6, 0.0, 0.8])  # 1 VO unit
    R = f.measurement_noise(PoseMeasurement(0, f.x.clone.p_VC + step, f.x.clone.q_VC))
    assert math.sqrt(R[0, 0]) == pytest.approx(math.hypot(0.003 * 2.0, 0.05 * 1.0))
    assert math.sqrt(R[3, 3]) == pytest.approx(o.vo_increment_sigma_theta)
    R_pose = f.measurement_noise(PoseMeasurement(0, step, f.x.clone.q_VC), increment=False)
    assert math.sqrt(R_pose[0, 0]) == pytest.approx(o.vo_sigma_p * 2.0)  # poses: unchanged


@pytest.mark.parametrize("relative", [False, True])
def test_moving_the_world_origin_changes_no_prediction(relative: bool) -> None:
    """translate_world: positions (state, clone, snapshots) move; a delayed update is the same."""
    f, samples = _filter_with_motion(FilterOptions(vo_relative=relative))
    f.anchor(PoseMeasurement(samples[0].t_ns, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])))
    poses = {k: PoseMeasurement(samples[k].t_ns, np.array([0.05 * k / 10, 0.001 * k, 0.0]),
                                np.array([1.0, 0.0, 0.0, 0.0])) for k in (20, 40, 60, 80)}
    for k, s in enumerate(samples[1:100], start=1):
        f.propagate(s)
        if k in poses and k != 80:
            f.update_pose(poses[k])
    moved = copy.deepcopy(f)
    d = np.array([120.0, -35.0, 4.0])
    moved.translate_world(d)
    assert np.allclose(moved.x.p_WI, f.x.p_WI + d) and np.allclose(moved.x.p_pivot,
                                                                   f.x.p_pivot + d)
    assert all(np.allclose(a[1].p_WI, b[1].p_WI + d)
               for a, b in zip(moved._snapshots, f._snapshots))
    if relative:
        assert moved.x.clone is not None and f.x.clone is not None
        assert np.allclose(moved.x.clone.p_WI, f.x.clone.p_WI + d)
    # the pose at sample 80 arrives late (the filter is at 99): the same residual and update
    ra, rb = f.update_pose(poses[80]), moved.update_pose(poses[80])
    assert ra.accepted and rb.accepted
    assert np.allclose(ra.r, rb.r, atol=1e-9)
    assert np.allclose(moved.x.p_WI - d, f.x.p_WI, atol=1e-9)
    assert moved.x.s == pytest.approx(f.x.s, abs=1e-12)


@pytest.mark.parametrize("f", [1.0, 0.4, 0.0])
def test_measurement_jacobian_with_a_clock_offset_matches_numerical(f: float) -> None:
    """
    The pose predicted td after its stamp: every block and the td column, numerically.

    Also with td only partly (``f`` 0.4) or not at all (0) in the position, as the filter
    phases it in while it learns it: the rotation always takes all of td.
    """
    x = random_state()
    x.td = 0.08
    w = RNG.normal(size=3) * 0.5

    def err(dx: np.ndarray) -> np.ndarray:
        x1 = x.copy()
        x1.inject(dx)
        p0, q0 = measurement.predict(x, w, f)
        p1, q1 = measurement.predict(x1, w, f)
        return np.concatenate([p1 - p0, small_angle_error(q1, q0)])

    H = measurement.jacobian(x, w, f)
    assert np.abs(H[3:6, st.TD]).max() > 0.1
    assert (np.abs(H[0:3, st.V]).max() > 0.02) == (f > 0.0)
    eps = 1e-6
    for name, sl in [*BLOCKS.items(), ("td", slice(st.TD, st.TD + 1))]:
        for i in range(sl.start, sl.stop):
            dx = np.zeros(st.N_ERR)
            dx[i] = eps
            num = (err(dx) - err(-dx)) / (2 * eps)
            np.testing.assert_allclose(H[:, i], num, atol=1e-6, rtol=1e-5,
                                       err_msg=f"column {i} ({name})")
    # the position moves by f v td (the lever arm turns with all of td)
    x0 = x.copy()
    x0.td = 0.0
    x0.q_WI = measurement.camera_at_pose_time(x, w)[2]
    np.testing.assert_allclose(measurement.camera_at_pose_time(x, w, f)[0],
                               measurement.camera_at_pose_time(x0)[0] + f * x.v_WI * x.td,
                               atol=1e-12)
    if f != 1.0:
        return
    # without an offset the prediction is the stamp's own pose, whatever the rate
    x.td = 0.0
    np.testing.assert_array_equal(measurement.predict(x, w)[0], measurement.predict(x)[0])


def test_the_filter_finds_the_vos_clock_offset_and_the_trajectory_gains() -> None:
    """
    A VO stamped 80 ms early: the filter finds td within 3 sigma, and the fused path is better.

    Measured (150 s built-in drive, seed 1): td 74 +- 12 ms, ATE 0.49 m against 1.04 m with td
    not estimated; on time it finds 0 +- 12 ms.
    """
    from vio_ros.core.evaluation.fusion import metrics, on_imu_clock

    base = simulated_inputs(150.0, 2.5, 1)
    ate = {}
    for shift, on in ((-0.08, True), (-0.08, False), (0.0, True)):
        o = PipelineOptions()
        o.filter.estimate_time_offset = on
        inputs = on_imu_clock(base, shift)
        m = metrics(run_fusion(inputs, o), inputs)
        ate[shift, on] = m["ate_se3_m"]
        td, sd = m["time_offset_estimate_s"], m["time_offset_estimate_sigma_s"]
        if not on:
            assert td is None and sd is None
            continue
        assert sd < 0.02
        assert abs(td - (-shift)) < 3.0 * sd, (shift, td, sd)
    assert ate[-0.08, True] < 0.7 * ate[-0.08, False]


def test_an_unlearned_clock_offset_stays_out_of_the_position_model() -> None:
    """
    The clock offset enters the position as it is learned (``time_offset_position_sigma``).

    At its prior std the position's part of S is that of the filter without td, so a td never
    learned (a straight drive) does not discount the along-track positions; at the option's
    std and below, all of it (S gains sigma_td^2 h h^T); linear between.
    """
    o = FilterOptions(estimate_time_offset=True, sigma_time_offset0=0.05,
                      time_offset_position_sigma=0.01)
    on, samples = _filter_with_motion(o)
    off, _ = _filter_with_motion(FilterOptions(estimate_time_offset=False))
    poses = _poses_along(off, samples, 20)
    for s in samples[1:21]:
        on.propagate(s)
        off.propagate(s)
    assert on.td_position_weight() == pytest.approx(0.0, abs=1e-9)
    assert off.td_position_weight() == 1.0  # without the state
    i = list(on.active).index(st.TD)
    learned = copy.deepcopy(on)
    learned.P[i, i] = 0.01**2
    assert learned.td_position_weight() == pytest.approx(1.0)
    h = measurement.jacobian(learned.x, learned._rate(learned.x))[0:3, st.TD]
    assert np.linalg.norm(h) > 0.5  # v = 1 m/s, lambda 1
    ra, rb, rc = (g.update_pose(poses[20]) for g in (on, off, learned))
    assert ra.accepted and rb.accepted and rc.accepted
    np.testing.assert_allclose(ra.S[0:3, 0:3], rb.S[0:3, 0:3], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rc.S[0:3, 0:3], rb.S[0:3, 0:3] + 0.01**2 * np.outer(h, h),
                               rtol=1e-9, atol=1e-12)
    for sigma, weight in ((0.03, 0.5), (0.01, 1.0), (0.004, 1.0), (0.06, 0.0)):
        on.P[i, i] = sigma**2
        assert on.td_position_weight() == pytest.approx(weight)


def test_the_clock_offset_is_not_estimated_with_relative_updates() -> None:
    """vo_relative measures increments: td is not among its states (the option is ignored)."""
    on = Eskf(FilterOptions(estimate_time_offset=True), ImuNoise())
    rel = Eskf(FilterOptions(estimate_time_offset=True, vo_relative=True), ImuNoise())
    off = Eskf(FilterOptions(estimate_time_offset=False), ImuNoise())
    assert FilterOptions().estimate_time_offset  # on by default
    assert st.TD in on.active
    assert st.TD not in rel.active and st.TD not in off.active
    assert off.time_offset is None
    # the shipped options file that turns it off (README: the sweeps without the clock offset)
    from pathlib import Path

    from vio_ros.tools.common import load_options
    shipped = Path(__file__).resolve().parents[1] / "config" / "no_time_offset.yaml"
    assert not load_options(str(shipped)).filter.estimate_time_offset


def _driving_filter(options: FilterOptions, seconds: float) -> tuple[Eskf, list[ImuSample]]:
    """Return a filter anchored at the origin, driving at 10 m/s, and ``seconds`` of IMU."""
    f = Eskf(options, ImuNoise())
    x = NominalState()
    x.v_WI = np.array([10.0, 0.0, 0.0])
    x.s = math.log(2.0)
    samples = [ImuSample(k * 5_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81]))
               for k in range(int(seconds * 200) + 1)]
    f.initialize(samples[0], x, f.default_sigmas(0.1))
    f.anchor(PoseMeasurement(0, *measurement.predict(f.x)))
    return f, samples


def _predicted_position_cov(f: Eskf) -> np.ndarray:
    """H P H^T of the position part of the next pose (3x3, VO units^2)."""
    H = measurement.jacobian(f.x, f._rate(f.x), f.td_position_weight())[:3, f.active]
    return np.asarray(H @ f.P @ H.T)


def test_repivoting_changes_no_prediction_and_no_predicted_covariance() -> None:
    """
    Moving the scale's pivot to the camera is a change of parameters, not of the model.

    60 m from the anchor, the pose's prediction and its covariance H P H^T stay as they were
    (to rounding), while the lever arm of s in H (lambda R_VW (p_WC - p_pivot)) goes to zero.
    """
    f, samples = _driving_filter(FilterOptions(repivot=True), 6.0)
    for s in samples[1:]:
        f.propagate(s)
    z0 = measurement.predict(f.x)
    cov0 = _predicted_position_cov(f)
    H0 = measurement.jacobian(f.x)
    assert np.linalg.norm(H0[:3, st.S]) > 100.0  # 2 x 60 m: the pivot is far behind
    f._repivot()
    z1 = measurement.predict(f.x)
    np.testing.assert_allclose(z1[0], z0[0], atol=1e-9)
    np.testing.assert_allclose(z1[1], z0[1], atol=1e-12)
    np.testing.assert_allclose(_predicted_position_cov(f), cov0, rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(measurement.jacobian(f.x)[:3, st.S]) < 1e-9
    np.testing.assert_allclose(f.P, f.P.T, atol=1e-12)


def test_repivoting_keeps_the_scale_walk_to_the_motion_since_the_last_pose() -> None:
    """
    Far from the anchor, lambda's random walk scales the whole way back to it without re-pivoting.

    Poses every 0.1 s while driving 60 m: the next pose's predicted position std is then far
    above what the 0.1 s since the last pose can explain with the pivot at the anchor, and close
    to it with the pivot moved after each accepted pose.
    """
    stds = {}
    for repivot in (False, True):
        f, samples = _driving_filter(FilterOptions(repivot=repivot, scale_random_walk=0.01), 6.0)
        truth = copy.deepcopy(f)
        for k, s in enumerate(samples[1:], start=1):
            f.propagate(s)
            truth.propagate(s)
            if k % 20 == 0:
                z = PoseMeasurement(s.t_ns, *measurement.predict(truth.x))
                assert f.update_pose(z).accepted
        for s in samples[1:21]:  # 0.1 s on
            f.propagate(ImuSample(s.t_ns + samples[-1].t_ns, s.w, s.a))
        stds[repivot] = float(np.sqrt(np.trace(_predicted_position_cov(f)) / 3))
    # scale walk 0.01 / sqrt(s) over 0.1 s at 60 m (x lambda 2): 0.38 VO units about the anchor
    assert stds[False] > 0.2
    assert stds[True] < 0.5 * stds[False]


def test_the_vo_position_error_is_gauss_markov_and_measured_with_the_pose() -> None:
    """
    e_vo decays as exp(-dt / tau) at its stationary variance (sigma lambda)^2 between poses.

    A pose offset from the prediction moves e_vo by its share of the residual (H's block is
    the identity), and the state is only active with absolute poses.
    """
    o = FilterOptions(vo_error_sigma=0.1, vo_error_tau_s=0.5)
    f, samples = _driving_filter(o, 1.0)
    rows = [list(f.active).index(i) for i in range(st.E_VO.start, st.E_VO.stop)]
    np.testing.assert_allclose(np.diag(f.P)[rows], (0.1 * 2.0) ** 2)  # in VO units (lambda 2)
    f.x.e_vo = np.array([0.2, -0.1, 0.05])
    e0 = f.x.e_vo.copy()
    for s in samples[1:]:
        f.propagate(s)
    np.testing.assert_allclose(f.x.e_vo, e0 * math.exp(-1.0 / 0.5), rtol=1e-9)
    np.testing.assert_allclose(np.diag(f.P)[rows], (0.1 * 2.0) ** 2, rtol=1e-2)
    z_p, z_q = measurement.predict(f.x)
    z = PoseMeasurement(samples[-1].t_ns, z_p + np.array([0.3, 0, 0]), z_q)
    H, r = f._model(f.x, z)
    K = f.P @ H.T @ np.linalg.inv(H @ f.P @ H.T + f.measurement_noise(z))
    assert np.abs(K[rows] @ r).max() > 1e-3  # e_vo takes a share of the residual ...
    before = f.x.e_vo.copy()
    assert f.update_pose(z).accepted
    np.testing.assert_allclose(f.x.e_vo - before, K[rows] @ r, rtol=1e-6)  # ... its gain's
    g = Eskf(FilterOptions(vo_error_sigma=0.1, vo_relative=True), ImuNoise())
    assert not set(range(st.E_VO.start, st.E_VO.stop)) & set(g.active.tolist())


def test_the_vo_orientation_error_is_gauss_markov_and_measured_with_the_rotation() -> None:
    """
    e_th decays as exp(-dt / tau) at its stationary variance sigma^2 between poses.

    A pose turned from the prediction moves e_th by its share of the rotation residual, a pose
    moved from it all but leaves e_th alone (no position row), a new anchor restarts it, and
    the state is only active with absolute poses.
    """
    o = FilterOptions(vo_rotation_error_sigma=0.02, vo_rotation_error_tau_s=0.5,
                      vo_sigma_theta=0.002)
    f, samples = _driving_filter(o, 1.0)
    rows = [list(f.active).index(i) for i in range(st.E_TH.start, st.E_TH.stop)]
    np.testing.assert_allclose(np.diag(f.P)[rows], 0.02**2)
    f.x.e_th = np.array([0.02, -0.01, 0.005])
    e0 = f.x.e_th.copy()
    for s in samples[1:]:
        f.propagate(s)
    np.testing.assert_allclose(f.x.e_th, e0 * math.exp(-1.0 / 0.5), rtol=1e-9)
    np.testing.assert_allclose(np.diag(f.P)[rows], 0.02**2, rtol=1e-2)
    z_p, z_q = measurement.predict(f.x)
    H = measurement.jacobian(f.x, f._rate(f.x), f.td_position_weight())
    assert not H[0:3, st.E_TH].any()  # the positions do not see it
    moved = copy.deepcopy(f)
    before = f.x.e_th.copy()
    assert moved.update_pose(PoseMeasurement(samples[-1].t_ns, z_p + np.array([0.1, 0, 0]),
                                             z_q)).accepted
    # ... a moved pose moves it only through S's coupling of the blocks (the attitude's)
    assert np.abs(moved.x.e_th - before).max() < 1e-4
    turned = quat_multiply(quat_exp(np.array([0.0, 0.0, 0.01])), z_q)
    res = f.update_pose(PoseMeasurement(samples[-1].t_ns, z_p, turned))
    assert res.accepted
    d = f.x.e_th - before
    assert 0.002 < d[2] < 0.01 and abs(d[0]) < 1e-3  # its share of the 10 mrad turn
    f.anchor(PoseMeasurement(samples[-1].t_ns, *measurement.predict(f.x)))
    assert not f.x.e_th.any()
    np.testing.assert_allclose(np.diag(f.P)[rows], 0.02**2)
    g = Eskf(FilterOptions(vo_rotation_error_sigma=0.02, vo_relative=True), ImuNoise())
    assert not set(range(st.E_TH.start, st.E_TH.stop)) & set(g.active.tolist())
    with pytest.raises(OptionsError, match="vo_rotation_error_sigma"):
        FilterOptions(vo_rotation_error_sigma=-0.1).validate()
    with pytest.raises(OptionsError, match="vo_rotation_error_tau_s"):
        FilterOptions(vo_rotation_error_tau_s=0.0).validate()
