"""Offline fusion of an IMU file and a VO trajectory, and its metrics (shared by vio_fuse/sweep)."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.calibration import VoClockOptions, VoClockResult, vo_clock
from vio_ros.core.eskf import ImuSample
from vio_ros.core.evaluation.alignment import ate_rms, consistent_pairs, umeyama
from vio_ros.core.evaluation.truth import held_rates, speed_jumps
from vio_ros.core.geometry import Array, quat_to_rot, quats_to_rots
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig, ImuData
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import ImuNoise, PipelineOptions
from vio_ros.core.pipeline import FusionPipeline, FusionRecord, Phase
from vio_ros.core.scale_check import ScaleCheck
from vio_ros.core.trajectory import Trajectory


@dataclass
class FusionInputs:
    """
    Everything one fusion run reads.

    IMU, VO camera poses (VO units), sensors, optional truth (body pose in its own world frame).
    """

    imu: ImuData
    vo: Trajectory
    camera: CameraConfig
    noise: ImuNoise
    gt: Trajectory | None = None
    imu_name: str = "imu"
    vo_name: str = "vo"
    vo_time_offset_s: float = 0.0  # what :func:`on_imu_clock` added to the VO's stamps [s]


@dataclass
class FusionResult:
    """Records of the run, the pipeline (for counters) and the wall time."""

    records: list[FusionRecord]
    pipeline: FusionPipeline
    runtime_s: float
    vo: Trajectory  # the VO actually fused (after --vo-scale)


def check_overlap(inputs: FusionInputs) -> None:
    """Raise DataError unless the VO poses overlap the IMU by at least 1 s."""
    imu, vo = inputs.imu, inputs.vo
    lo = max(int(imu.t_ns[0]), int(vo.t_ns[0]))
    hi = min(int(imu.t_ns[-1]), int(vo.t_ns[-1]))
    if hi - lo < 1_000_000_000:
        raise DataError(inputs.vo_name,
                        f"VO ({vo.t_ns[0] * 1e-9:.3f}..{vo.t_ns[-1] * 1e-9:.3f} s) and IMU "
                        f"({imu.t_ns[0] * 1e-9:.3f}..{imu.t_ns[-1] * 1e-9:.3f} s, "
                        f"{inputs.imu_name}) overlap by less than 1 s")


def on_imu_clock(inputs: FusionInputs, offset_s: float) -> FusionInputs:
    """
    Return ``inputs`` with the VO's stamps moved onto the IMU's clock: t_imu = t_vo + offset.

    Every later use (the filter, the true scale, the metrics) then sees one VO; the offset is
    kept in ``vo_time_offset_s`` (added to what was there).
    """
    if offset_s == 0.0:
        return inputs
    vo = inputs.vo
    moved = Trajectory(vo.t_ns + round(offset_s * 1e9), vo.p.copy(), vo.q.copy())
    return dataclasses.replace(inputs, vo=moved,
                               vo_time_offset_s=inputs.vo_time_offset_s + offset_s)


def with_vo_clock(inputs: FusionInputs, options: VoClockOptions | None = None
                  ) -> tuple[FusionInputs, VoClockResult | None]:
    """
    Estimate the VO's time offset to the IMU (:func:`vo_clock`); apply it when reliable.

    Returns the inputs (on the IMU's clock when the estimate is reliable, else unchanged) and
    the estimate (None: too few rotating pose pairs inside the IMU's span).
    """
    est = vo_clock(inputs.vo.t_ns, inputs.vo.q, inputs.imu, inputs.camera, options)
    if est is None or not est.reliable:
        return inputs, est
    return on_imu_clock(inputs, est.time_offset_s), est


def scaled(vo: Trajectory, factor: float) -> Trajectory:
    """VO with positions multiplied by ``factor`` (the thesis' way of setting the true scale)."""
    return Trajectory(vo.t_ns.copy(), vo.p * factor, vo.q.copy())


def run_fusion(inputs: FusionInputs, options: PipelineOptions, vo_scale: float = 1.0,
               keep_records: int | None = None) -> FusionResult:
    """
    Fuse every IMU sample and VO pose in stamp order through :class:`FusionPipeline`.

    ``keep_records``: as the pipeline's (None: all records, which the metrics need).
    """
    check_overlap(inputs)
    vo = scaled(inputs.vo, vo_scale) if vo_scale != 1.0 else inputs.vo
    pipe = FusionPipeline(options, inputs.noise, q_IC=inputs.camera.q_IC,
                          p_IC=inputs.camera.p_IC, keep_records=keep_records)
    start = time.perf_counter()
    vo_t = vo.t_ns.tolist()
    j = 0
    imu = inputs.imu
    for t, w, a in zip(imu.t_ns.tolist(), imu.w, imu.a):
        while j < len(vo_t) and vo_t[j] <= t:
            pipe.add_vo(PoseMeasurement(vo_t[j], vo.p[j], vo.q[j]))
            j += 1
        pipe.add_imu(ImuSample(t, w, a))
    pipe.finish()
    return FusionResult(pipe.records, pipe, time.perf_counter() - start, vo)


def true_scale(vo: Trajectory, gt: Trajectory, camera: CameraConfig,
               span_ns: tuple[int, int] | None = None) -> float:
    """
    Sim(3) scale of the VO camera positions to the ground-truth camera positions.

    (VO units per metre; the GT -> VO similarity), over their common time span, cut to
    ``span_ns`` (first, last stamp [ns]) when given: the span the filter fused, i.e. the IMU's
    (:func:`fused_span`). Every tool and test uses this one definition.
    """
    return _sim3_scale(truth_consistent_vo(vo, gt, camera)[0], gt, camera, span_ns)


def _sim3_scale(vo: Trajectory, gt: Trajectory, camera: CameraConfig,
                span_ns: tuple[int, int] | None) -> float:
    """:func:`true_scale` of a VO already through :func:`truth_consistent_vo`."""
    vo_c, gt_c = common_camera_positions(vo, gt, camera, span_ns)
    return umeyama(gt_c, vo_c, with_scale=True).scale


def truth_consistent_vo(vo: Trajectory, gt: Trajectory, camera: CameraConfig
                        ) -> tuple[Trajectory, int]:
    """
    Return ``vo`` without the poses inside the truth that no GT -> VO Sim(3) explains, and how many.

    :func:`alignment.consistent_pairs` over the VO poses inside the truth's span (the rest are
    kept; the truth metrics do not use them): junk a VO put out for a while (frozen, zeros, far
    off) would otherwise pull the similarity, hence the true scale and every error against it.
    The truth metrics (:func:`true_scale`, :func:`metrics`) all use this one cleaned VO.
    """
    inside = np.nonzero((vo.t_ns >= gt.t_ns[0]) & (vo.t_ns <= gt.t_ns[-1]))[0]
    if len(inside) < 3:
        return vo, 0
    vo_c, gt_c = common_camera_positions(vo, gt, camera)
    ok = consistent_pairs(gt_c, vo_c)
    if bool(np.all(ok)):
        return vo, 0
    keep = np.ones(len(vo), dtype=bool)
    keep[inside[~ok]] = False
    return Trajectory(vo.t_ns[keep], vo.p[keep], vo.q[keep]), int(np.count_nonzero(~ok))


def segment(inputs: FusionInputs, start_s: float, duration_s: float | None) -> FusionInputs:
    """
    Cut the IMU, VO and truth to ``[t0 + start_s, t0 + start_s + duration_s]`` [s].

    t0 is the later of the first IMU and VO stamps; ``duration_s`` None runs to the end. A
    segment starts wherever the recording is (moving, mid-drive): another experiment on the
    same sequence, not a repeat.
    """
    t0 = max(int(inputs.imu.t_ns[0]), int(inputs.vo.t_ns[0])) + round(start_s * 1e9)
    t1 = None if duration_s is None else t0 + round(duration_s * 1e9)

    def cut(t: NDArray[np.int64]) -> NDArray[np.bool_]:
        return (t >= t0) & (t <= t1) if t1 is not None else t >= t0

    imu, vo, gt = inputs.imu, inputs.vo, inputs.gt
    mi, mv = cut(imu.t_ns), cut(vo.t_ns)
    if mi.sum() < 10 or mv.sum() < 10:
        raise DataError(inputs.vo_name, f"segment from {start_s} s: fewer than 10 IMU samples "
                                        "or VO poses")
    return dataclasses.replace(
        inputs, imu=ImuData(imu.t_ns[mi], imu.w[mi], imu.a[mi]),
        vo=Trajectory(vo.t_ns[mv], vo.p[mv], vo.q[mv]),
        gt=None if gt is None else Trajectory(gt.t_ns[cut(gt.t_ns)], gt.p[cut(gt.t_ns)],
                                              gt.q[cut(gt.t_ns)]))


def fused_span(inputs: FusionInputs) -> tuple[int, int] | None:
    """Return the IMU's (first, last) stamp [ns]: VO poses outside it are never fused."""
    t = inputs.imu.t_ns
    return (int(t[0]), int(t[-1])) if len(t) else None


def common_camera_positions(vo: Trajectory, gt: Trajectory, camera: CameraConfig,
                            span_ns: tuple[int, int] | None = None) -> tuple[Array, Array]:
    """
    (VO positions, GT camera positions p_WI + R_WI p_IC) at the VO stamps inside the GT.

    ``span_ns``: only the VO stamps inside this (first, last) span [ns] too.
    """
    mask = (vo.t_ns >= gt.t_ns[0]) & (vo.t_ns <= gt.t_ns[-1])
    if span_ns is not None:
        mask &= (vo.t_ns >= span_ns[0]) & (vo.t_ns <= span_ns[1])
    if mask.sum() < 3:
        raise DataError("ground truth", "fewer than 3 VO poses inside the ground truth's span"
                        + (" and the IMU's" if span_ns is not None else ""))
    g = gt.interpolate(vo.t_ns[mask])
    gt_c = g.p + np.einsum("nij,j->ni", quats_to_rots(g.q), camera.p_IC)
    return vo.p[mask], gt_c


def _t_within(t: Array, err: Array, band: float) -> float | None:
    """Earliest t from which err stays < band to the end (None if the last is outside)."""
    outside = np.nonzero(err >= band)[0]
    if len(outside) == 0:
        return float(t[0])
    last = int(outside[-1])
    if last == len(err) - 1:
        return None
    return float(t[last + 1])


def metrics(result: FusionResult, inputs: FusionInputs,
            scale_from_ns: int | None = None) -> dict[str, Any]:
    """
    Compute the metrics.json dictionary (truth keys only when inputs.gt is set).

    ``scale_from_ns``: the scale metrics use the records from this stamp on (the VO map whose
    poses ``inputs.vo`` holds, when the VO re-initialised); the trajectory metrics use all.
    """
    pipe = result.pipeline
    # causal records only (a replay re-estimates the past with a lambda0 from later data), but
    # a filter started at the end of the data (pipe.finish) has nothing else
    recs = [r for r in result.records if (not r.replayed or pipe.started_at_end)
            and (scale_from_ns is None or r.t_ns >= scale_from_ns)]
    stats = pipe.stats
    checks = [c for c in (pipe.scale_check, pipe.scale_recheck) if c is not None]
    # the filter's own estimate of the VO's remaining clock offset (estimate_time_offset)
    td = pipe.filter.time_offset if pipe.phase is Phase.RUNNING else None
    out: dict[str, Any] = {
        "updates": stats.updates,
        "rejected_updates": stats.rejected_updates,
        "reanchors": stats.reanchors,
        "faulty_vo_runs": stats.faulty_vo_runs,
        "nis_mean": stats.nis_mean,
        **stats.innovation_summary(),  # the innovation split up (PipelineStats)
        "runtime_s": result.runtime_s,
        "final_scale": recs[-1].scale if recs else None,
        "final_scale_sigma": recs[-1].scale_sigma if recs else None,
        "init_delay_s": ((pipe.init_ns - pipe.first_vo_ns) * 1e-9
                         if pipe.init_ns is not None and pipe.first_vo_ns is not None else None),
        "initial_scale": pipe.alignment.scale if pipe.alignment else None,
        "initial_scale_rel_sigma": pipe.alignment.rel_sigma if pipe.alignment else None,
        "init_at_end_of_data": pipe.started_at_end,
        "rejection_reasons": dict(stats.reasons),
        "imu_rejected": stats.imu_rejected,  # IMU samples dropped, by reason (PipelineStats)
        "imu_rejection_reasons": dict(stats.imu_reasons),
        "scale_check": _scale_check(pipe, pipe.scale_check),
        "scale_recheck": _scale_check(pipe, pipe.scale_recheck),
        "scale_restarted": any(c.restarted for c in checks) if checks else None,
        "standstill_updates": len(pipe.standstill_records),
        # no standstill: the gyro bias fitted to the VO's rotations that started the filter
        "gyro_bias_fit": None if pipe.gyro_bias_fit is None else {
            "b_g_rad_s": pipe.gyro_bias_fit.b_g.tolist(),
            "sigma_rad_s": np.sqrt(np.diag(pipe.gyro_bias_fit.covariance)).tolist(),
            "residual_rms_rad": pipe.gyro_bias_fit.residual_rms_rad,
            "pairs": pipe.gyro_bias_fit.pairs,
            "time_offset_s": pipe.gyro_bias_fit.time_offset_s,
            "time_offset_sigma_s": pipe.gyro_bias_fit.time_offset_sigma_s},
        "vo_time_offset_s": inputs.vo_time_offset_s,
        "time_offset_estimate_s": None if td is None else float(td[0]),
        "time_offset_estimate_sigma_s": None if td is None else float(td[1]),
        "standstill_drift_m": (float(np.max(np.linalg.norm(
            np.array([r.p_WI for r in pipe.standstill_records])
            - pipe.standstill_records[0].p_WI, axis=1))) if pipe.standstill_records else None),
    }
    gt = inputs.gt
    if gt is None:
        return out
    if not recs or pipe.first_vo_ns is None:  # never initialised: every truth metric is null
        out.update(dict.fromkeys(("true_scale", "final_scale_error", "scale_rms_error_abs",
                                  "t_within_5pct", "t_within_2pct", "sigma_coverage",
                                  "sigma_coverage_after_t5", "scale_nees_mean",
                                  "ate_se3_m", "ate_posyaw_m", "vo_ate_sim3_m",
                                  "ate_se3_causal_m", "ate_se3_after_10s_m",
                                  "vo_ate_sim3_after_10s_m", "truth_speed_jumps",
                                  "truth_first_speed_jump_s", "truth_held_rates",
                                  "truth_outlier_vo_poses")))
        return out
    span = fused_span(inputs)
    vo, out["truth_outlier_vo_poses"] = truth_consistent_vo(result.vo, gt, inputs.camera)
    result = dataclasses.replace(result, vo=vo)  # for the truth metrics below
    lam = _sim3_scale(vo, gt, inputs.camera, span)
    t0 = pipe.first_vo_ns if scale_from_ns is None else max(pipe.first_vo_ns, scale_from_ns)
    t = np.array([(r.t_ns - t0) * 1e-9 for r in recs])
    s = np.array([r.scale for r in recs])
    sig = np.array([r.scale_sigma for r in recs])
    err = np.abs(s - lam) / lam
    t5 = _t_within(t, err, 0.05)
    t2 = _t_within(t, err, 0.02)
    inside = np.abs(s - lam) <= 3.0 * sig
    cov_t5 = float(np.mean(inside[t >= t5])) if t5 is not None else None
    all_recs = [r for r in result.records if gt.t_ns[0] <= r.t_ns <= gt.t_ns[-1]]
    fused = np.array([r.p_WI for r in all_recs]).reshape(-1, 3)
    t_all = np.array([r.t_ns for r in all_recs], dtype=np.int64)
    g_body = gt.interpolate(t_all)
    vo_c, gt_c = common_camera_positions(result.vo, gt, inputs.camera, span)
    replayed = np.array([r.replayed for r in all_recs], dtype=bool)
    out.update(_ate_split(result, inputs, t_all, fused, g_body.p, replayed, span))
    out.update({
        "true_scale": lam,
        "final_scale_error": float(err[-1]),
        "scale_rms_error_abs": float(np.sqrt(np.mean((s - lam) ** 2))),
        "t_within_5pct": t5,
        "t_within_2pct": t2,
        # 3 sigma around lambda covers the truth: from the filter start to the end, and (the
        # older figure, from a start chosen with the truth) from t_within_5pct on
        "sigma_coverage": float(np.mean(inside)),
        "sigma_coverage_after_t5": cov_t5,
        # lambda's NEES (1 dof: 1 when sigma is honest) from the filter start
        "scale_nees_mean": float(np.mean(((s - lam) / sig) ** 2)),
        "ate_se3_m": ate_rms(fused, g_body.p, umeyama(fused, g_body.p, with_scale=False))
        if len(fused) >= 3 else None,
        "ate_posyaw_m": ate_rms(fused, g_body.p, umeyama(fused, g_body.p, yaw_only=True))
        if len(fused) >= 3 else None,
        "vo_ate_sim3_m": ate_rms(vo_c, gt_c, umeyama(vo_c, gt_c, with_scale=True)),
        "path_length_m": float(np.sum(np.linalg.norm(np.diff(g_body.p, axis=0), axis=1))),
    })
    out.update(_truth_jumps(gt, span, t0))
    out.update(_mean_unit_metrics(recs, t, lam))
    return out


ATE_LATE_S = 10.0  # ``ate_se3_after_10s_m``: from this long after the first record [s]


def _ate_split(result: FusionResult, inputs: FusionInputs, t: NDArray[np.int64], p_WI: Array,
               g_p: Array, replayed: NDArray[np.bool_],
               span: tuple[int, int] | None) -> dict[str, Any]:
    """
    Split the fused ATE: the causal records only, and the records from ATE_LATE_S on.

    The records inside the truth: stamps ``t`` (N,) [ns], fused positions ``p_WI`` (N, 3) [m],
    the truth's body positions at them ``g_p`` (N, 3) [m], which were ``replayed`` (N,).
    ``ate_se3_m`` is over every record, the initialisation window's replay
    included: that replay re-estimates the past once the filter starts (vio_fuse writes it),
    while a live node published a dead reckoning then. ``ate_se3_causal_m`` leaves the replay
    out (as the scale metrics do). ``ate_se3_after_10s_m`` starts ATE_LATE_S after the first
    record, with the VO's Sim(3) ATE over the same poses (``vo_ate_sim3_after_10s_m``) to
    compare with: it separates the start's lambda transient from the rest. None where fewer
    than 3 records (or VO poses) are left.
    """
    def ate(keep: NDArray[np.bool_]) -> float | None:
        if int(keep.sum()) < 3:
            return None
        p = p_WI[keep]
        return ate_rms(p, g_p[keep], umeyama(p, g_p[keep], with_scale=False))

    out: dict[str, Any] = {"ate_se3_causal_m": ate(~replayed), "ate_se3_after_10s_m": None,
                           "vo_ate_sim3_after_10s_m": None}
    if len(t) == 0 or span is None:
        return out
    late_ns = int(t[0]) + int(ATE_LATE_S * 1e9)
    out["ate_se3_after_10s_m"] = ate(t >= late_ns)
    gt = inputs.gt
    assert gt is not None
    if out["ate_se3_after_10s_m"] is not None and late_ns < span[1]:
        try:
            vo_c, gt_c = common_camera_positions(result.vo, gt, inputs.camera,
                                                 (max(span[0], late_ns), span[1]))
        except DataError:
            return out
        out["vo_ate_sim3_after_10s_m"] = ate_rms(vo_c, gt_c, umeyama(vo_c, gt_c))
    return out


def _mean_unit_metrics(recs: list[FusionRecord], t: Array, lam: float) -> dict[str, Any]:
    """
    Hold the unit-wander model's mean exp(m) against the truth (one scale over the run).

    With ``filter.scale_wander_sigma`` > 0 lambda = exp(s) is the VO's unit now, which wanders
    about exp(m); the truth is the unit over the whole run, so m and its std are what to hold
    against it. ``mean_scale_*``: its final error, t_within_5pct, 3 sigma coverage from the
    filter start and NEES (1 dof); None without the model. ``t`` (N,) [s] per record.
    """
    keys = ("mean_scale_final_error", "mean_scale_t_within_5pct", "mean_scale_sigma_coverage",
            "mean_scale_nees_mean")
    if not recs or recs[-1].mean_scale is None:
        return dict.fromkeys(keys)
    m = np.array([math.nan if r.mean_scale is None else r.mean_scale for r in recs])
    sig = np.array([math.nan if r.mean_scale_sigma is None else r.mean_scale_sigma
                    for r in recs])
    err = np.abs(m - lam) / lam
    z = (m - lam) / np.maximum(sig, 1e-12)
    return dict(zip(keys, (float(err[-1]), _t_within(t, err, 0.05),
                           float(np.mean(np.abs(z) <= 3.0)), float(np.mean(z * z))), strict=True))


def _truth_jumps(gt: Trajectory, span: tuple[int, int] | None, t0_ns: int) -> dict[str, Any]:
    """
    Count the truth's speed jumps (:func:`truth.speed_jumps`) in the fused span.

    ``truth_first_speed_jump_s``: the first one's time after ``t0_ns`` (the first VO pose) [s],
    or None. With a synthesised IMU, the IMU has them too, and the images do not.
    ``truth_held_rates``: the stretches in the span where the truth holds its angular rate
    (:func:`truth.held_rates`: a gap in its record bridged at one rate).
    """
    jumps = speed_jumps(gt)
    held = held_rates(gt)
    if span is not None:
        jumps = jumps[(jumps >= span[0]) & (jumps <= span[1])]
        held = [(a, b) for a, b in held if b >= span[0] and a <= span[1]]
    return {"truth_speed_jumps": len(jumps),
            "truth_first_speed_jump_s": float((jumps[0] - t0_ns) * 1e-9) if len(jumps) else None,
            "truth_held_rates": len(held)}


def _scale_check(pipe: FusionPipeline, c: ScaleCheck | None) -> dict[str, Any] | None:
    """Describe a lambda0 re-check ``c`` (stamps: seconds after the first VO pose)."""
    if c is None:
        return None
    first = pipe.first_vo_ns if pipe.first_vo_ns is not None else c.t_ns  # (0 is a stamp)
    return {"t_s": (c.t_ns - first) * 1e-9,
            "filter_scale": c.filter_scale, "filter_sigma": c.filter_sigma,
            "alignment_scale": c.alignment_scale, "alignment_sigma": c.alignment_sigma,
            "restarted": c.restarted}


def records_to_trajectory(records: list[FusionRecord]) -> Trajectory:
    """Fused body poses T_WI at the VO stamps."""
    return Trajectory(np.array([r.t_ns for r in records], dtype=np.int64),
                      np.array([r.p_WI for r in records]).reshape(-1, 3),
                      np.array([r.q_WI for r in records]).reshape(-1, 4))


def yaw_series(records: list[FusionRecord]) -> Array:
    """Heading [rad] of the body x axis for each record (N,)."""
    out = []
    for r in records:
        R = quat_to_rot(r.q_WI)
        out.append(math.atan2(R[1, 0], R[0, 0]))
    return np.array(out)


def scale_diagnostics(records: list[FusionRecord], vo: Trajectory, gt: Trajectory,
                      camera: CameraConfig, start_ns: int, after_s: float = 20.0,
                      window_s: float = 10.0) -> dict[str, Any]:
    """
    Lambda against three readings of the VO's true unit, for a VO whose scale drifts.

    ``vo``: the poses of one VO map (VO units); ``gt``: the body truth; ``records``: the filter's
    (replayed ones skipped), from ``start_ns`` (the filter start, or the map's first pose).

    - ``max_scale_error_after_s``: max |lambda / true - 1| from ``after_s`` after ``start_ns``,
      true = the whole-run Sim(3) scale (the issue's "within X % after 20 s").
    - ``vo_mean_unit`` (VO path length / true path length, steps 10 poses apart) and
      ``final_scale_error_vs_mean_unit``: a drifting VO's whole-run Sim(3) scale also absorbs its
      heading drift; the path-length ratio is its mean unit.
    - ``local_scale_error_median`` / ``_max``: lambda against the Sim(3) scale of the VO over
      ``±window_s`` around each record (every ``window_s``; at most a quarter of the VO's span),
      the scale it has there.
    """
    from vio_ros.core.evaluation.alignment import umeyama

    recs = [r for r in records if not r.replayed and r.t_ns >= start_ns]
    vo = truth_consistent_vo(vo, gt, camera)[0]
    vo_c, gt_c = common_camera_positions(vo, gt, camera)
    mask = (vo.t_ns >= gt.t_ns[0]) & (vo.t_ns <= gt.t_ns[-1])
    t_vo = vo.t_ns[mask]
    out: dict[str, Any] = dict.fromkeys(("max_scale_error_after_s", "vo_mean_unit",
                                         "final_scale_error_vs_mean_unit",
                                         "local_scale_error_median", "local_scale_error_max",
                                         "local_sigma_coverage", "local_scale_nees_mean",
                                         "vo_unit_wander_sigma", "vo_unit_wander_tau_s"))
    out["after_s"] = after_s
    if not recs or len(vo_c) < 12:
        return out
    lam = umeyama(gt_c, vo_c, with_scale=True).scale
    late = [abs(r.scale / lam - 1.0) for r in recs if (r.t_ns - start_ns) * 1e-9 >= after_s]
    out["max_scale_error_after_s"] = float(max(late)) if late else None
    k = 10
    unit = float(np.sum(np.linalg.norm(vo_c[k:] - vo_c[:-k], axis=1))
                 / max(float(np.sum(np.linalg.norm(gt_c[k:] - gt_c[:-k], axis=1))), 1e-12))
    out["vo_mean_unit"] = unit
    out["final_scale_error_vs_mean_unit"] = abs(recs[-1].scale / unit - 1.0)
    t_rec = np.array([r.t_ns for r in recs])
    errs = []
    w = int(min(window_s, (t_vo[-1] - t_vo[0]) * 1e-9 / 4.0) * 1e9)  # short runs: 4 windows
    for tc in range(int(t_vo[0]) + w, int(t_vo[-1]) - w + 1, w):
        sel = np.abs(t_vo - tc) <= w
        i = int(np.searchsorted(t_rec, tc))
        if sel.sum() < 10 or i >= len(recs):
            continue
        local = umeyama(gt_c[sel], vo_c[sel], with_scale=True).scale
        errs.append(abs(recs[i].scale / local - 1.0))
    if errs:
        out["local_scale_error_median"] = float(np.median(errs))
        out["local_scale_error_max"] = float(np.max(errs))
    out.update(_local_coverage(recs, t_vo, vo_c, gt_c, w))
    return out


def local_units(t_vo: NDArray[np.int64], vo_c: Array, gt_c: Array, w: int,
                from_ns: int | None = None) -> tuple[Array, Array]:
    """
    Fit the VO's local unit every 1 s: the Sim(3) scale of its positions over +-``w`` ns.

    ``t_vo`` (N,) [ns] with the VO's and the truth's camera positions ``vo_c`` / ``gt_c``
    (N, 3); centres from ``from_ns`` (default: the first stamp + ``w``) to the last stamp - ``w``,
    each with at least 10 poses. Returns the centres (K,) [ns] and the units (K,) [VO units / m].
    """
    from vio_ros.core.evaluation.alignment import umeyama

    start = int(t_vo[0]) + w if from_ns is None else from_ns
    centres, units = [], []
    for tc in range(start, int(t_vo[-1]) - w + 1, 1_000_000_000):
        sel = np.abs(t_vo - tc) <= w
        if sel.sum() >= 10:
            centres.append(tc)
            units.append(umeyama(gt_c[sel], vo_c[sel], with_scale=True).scale)
    return np.array(centres, dtype=np.int64), np.array(units)


def _local_coverage(recs: list[FusionRecord], t_vo: NDArray[np.int64], vo_c: Array,
                    gt_c: Array, w: int) -> dict[str, Any]:
    """
    Lambda's 3 sigma against the VO's local unit: every 1 s, the Sim(3) scale over +-``w`` ns.

    ``local_sigma_coverage``: the fraction of those instants whose local unit lies within 3
    sigma of lambda; ``local_scale_nees_mean``: lambda's NEES (1 dof) against it. A VO whose
    unit wanders needs a sigma that covers the wander, not only the whole-run scale.
    """
    t_rec = np.array([r.t_ns for r in recs])
    inside, nees, units = [], [], []
    centres, locals_ = local_units(t_vo, vo_c, gt_c, w, int(max(t_vo[0] + w, t_rec[0])))
    for tc, local in zip(centres, locals_):
        i = int(np.searchsorted(t_rec, tc))
        if i >= len(recs):
            continue
        z = (recs[i].scale - local) / max(recs[i].scale_sigma, 1e-12)
        inside.append(abs(z) <= 3.0)
        nees.append(z * z)
        units.append(math.log(local))
    return {"local_sigma_coverage": float(np.mean(inside)) if inside else None,
            "local_scale_nees_mean": float(np.mean(nees)) if nees else None,
            "local_samples": len(inside)} | unit_wander(np.array(units))


def unit_wander(log_units: Array, step_s: float = 1.0) -> dict[str, Any]:
    """
    Measure the VO's unit wander for the filter's Gauss-Markov model: std, correlation time.

    ``log_units``: ln of the VO's local unit every ``step_s`` s (N,). Returns
    ``vo_unit_wander_sigma`` (std of ln unit about its mean [-]) and ``vo_unit_wander_tau_s``
    (the lag where its autocorrelation first falls below 1/e [s]); None with fewer than 20
    samples or no such lag. The local unit is a windowed fit, so both describe the wander as
    smoothed by that window (set ``filter.scale_wander_sigma`` / ``_tau_s`` from them).
    """
    out: dict[str, Any] = {"vo_unit_wander_sigma": None, "vo_unit_wander_tau_s": None}
    if len(log_units) < 20:
        return out
    d = log_units - log_units.mean()
    var = float(np.mean(d * d))
    out["vo_unit_wander_sigma"] = math.sqrt(var)
    if var <= 0.0:
        return out
    for lag in range(1, len(d) // 2):
        if float(np.mean(d[:-lag] * d[lag:])) / var < math.exp(-1.0):
            out["vo_unit_wander_tau_s"] = lag * step_s
            break
    return out
