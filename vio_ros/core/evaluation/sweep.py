"""The thesis' scale sweep: true scales x initial offsets (or automatic lambda0), in parallel."""

from __future__ import annotations

import copy
import math
import multiprocessing as mp
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vio_ros.core.evaluation.fusion import (
    FusionInputs,
    fused_span,
    metrics,
    run_fusion,
    scaled,
    true_scale,
)
from vio_ros.core.geometry import Array
from vio_ros.core.options import PipelineOptions

DEFAULT_TRUE_SCALES = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
DEFAULT_OFFSETS = (0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3)


@dataclass
class SweepCase:
    """One run: VO positions multiplied by ``vo_scale``; lambda0 = offset x true (None: auto)."""

    vo_scale: float
    offset: float | None


@dataclass
class CaseResult:
    """Metrics of a case and its scale curve (t [s] since first VO, relative error)."""

    case: SweepCase
    metrics: dict[str, Any]
    t: Array
    rel_error: Array


_INPUTS: FusionInputs | None = None
_OPTIONS: PipelineOptions | None = None


def run_case(case: SweepCase, inputs: FusionInputs | None = None,
             options: PipelineOptions | None = None) -> CaseResult:
    """Run one case (uses the process-global inputs in pool workers)."""
    inputs = inputs or _INPUTS
    options = copy.deepcopy(options or _OPTIONS)
    assert inputs is not None and options is not None and inputs.gt is not None
    lam = true_scale(scaled(inputs.vo, case.vo_scale), inputs.gt, inputs.camera,
                     fused_span(inputs))
    options.init.initial_scale = 0.0 if case.offset is None else case.offset * lam
    result = run_fusion(inputs, options, case.vo_scale)
    m = metrics(result, inputs)
    m["vo_scale"] = case.vo_scale
    m["offset"] = case.offset
    first = result.pipeline.first_vo_ns or 0
    recs = [r for r in result.records if not r.replayed]
    t = np.array([(r.t_ns - first) * 1e-9 for r in recs])
    rel = np.array([abs(r.scale / lam - 1.0) for r in recs])
    return CaseResult(case, m, t, rel)


def _init_worker(inputs: FusionInputs, options: PipelineOptions) -> None:
    global _INPUTS, _OPTIONS
    _INPUTS, _OPTIONS = inputs, options


def run_sweep(inputs: FusionInputs, options: PipelineOptions, cases: Sequence[SweepCase],
              jobs: int, progress: Callable[[int], None] | None = None) -> list[CaseResult]:
    """Run every case with ``jobs`` worker processes; results in case order."""
    if inputs.gt is None:
        raise ValueError("a sweep needs ground truth")
    results: list[CaseResult | None] = [None] * len(cases)
    if jobs <= 1:
        for i, c in enumerate(cases):
            results[i] = run_case(c, inputs, options)
            if progress:
                progress(1)
    else:
        ctx = mp.get_context("fork")
        with ctx.Pool(jobs, initializer=_init_worker, initargs=(inputs, options)) as pool:
            for i, res in pool.imap_unordered(_indexed, list(enumerate(cases))):
                results[i] = res
                if progress:
                    progress(1)
    return [r for r in results if r is not None]


def _indexed(item: tuple[int, SweepCase]) -> tuple[int, CaseResult]:
    return item[0], run_case(item[1])


def independent_experiments(results: Sequence[CaseResult]) -> int:
    """
    Count the cases that are not repeats of another: different lambda errors over time.

    With s = ln(lambda) and a VO noise proportional to lambda, multiplying the VO by any true
    scale gives the same relative errors (to ~1e-11): six true scales x seven offsets are seven
    experiments, not 42. Cases whose relative-error curves agree to 1e-7 count once.
    """
    kept: list[Array] = []
    for r in results:
        e = np.asarray(r.rel_error, dtype=np.float64)
        if not any(len(k) == len(e) and np.allclose(k, e, rtol=0.0, atol=1e-7) for k in kept):
            kept.append(e)
    return len(kept)


def summarize(results: Sequence[CaseResult]) -> dict[str, Any]:
    """summary.json: worst/RMS final errors, convergence times, coverage, NIS and NEES."""
    def vals(key: str) -> list[float]:
        return [r.metrics[key] for r in results if r.metrics.get(key) is not None]

    fe = vals("final_scale_error")
    abs_err = [abs(r.metrics["final_scale"] - r.metrics["true_scale"]) for r in results
               if r.metrics.get("final_scale") is not None]
    t5 = [r.metrics.get("t_within_5pct") for r in results]
    t5_num = [math.inf if v is None else v for v in t5]
    jumpy = {id(r) for r in results if r.metrics.get("truth_first_speed_jump_s") is not None
             and r.metrics["truth_first_speed_jump_s"] <= 30.0}
    cov = [r.metrics.get("sigma_coverage") for r in results]
    cov_t5 = [r.metrics.get("sigma_coverage_after_t5") for r in results]
    nis, nees = vals("nis_mean"), vals("scale_nees_mean")

    def ratios(ate: str, vo: str) -> list[float]:
        return [r.metrics[ate] / r.metrics[vo] for r in results
                if r.metrics.get(ate) is not None and r.metrics.get(vo)]

    return {
        "cases": len(results),
        "independent_experiments": independent_experiments(results),
        "max_final_scale_error": max(fe) if len(fe) == len(results) and fe else None,
        "rms_final_scale_error_rel": float(np.sqrt(np.mean(np.square(fe)))) if fe else None,
        "rms_final_scale_error_abs": float(np.sqrt(np.mean(np.square(abs_err))))
        if abs_err else None,
        "mean_scale_rms_error_abs": float(np.mean(vals("scale_rms_error_abs")))
        if vals("scale_rms_error_abs") else None,
        "median_t_within_5pct": _finite_or_none(float(np.median(t5_num))) if t5_num else None,
        "max_t_within_5pct": _finite_or_none(float(np.max(t5_num))) if t5_num else None,
        "cases_never_within_5pct": sum(v is None for v in t5),
        "cases_restarted": sum(bool(r.metrics.get("scale_restarted")) for r in results),
        # cases whose truth (and so a synthesised IMU) jumps in speed within the first 30 s,
        # where convergence is judged, and the slowest convergence among the others
        "cases_truth_jump_first_30s": len(jumpy),
        "max_t_within_5pct_without_truth_jump": _finite_or_none(max(
            (t for t, r in zip(t5_num, results) if id(r) not in jumpy), default=math.nan)),
        # from the filter start to the end (and, as before, from t_within_5pct on)
        "min_sigma_coverage": (min(0.0 if c is None else c for c in cov) if cov else None),
        "min_sigma_coverage_after_t5": (min(0.0 if c is None else c for c in cov_t5)
                                        if cov_t5 else None),
        # the VO update's NIS (6 dof: 6 when R and P are honest) and lambda's NEES (1 dof)
        "min_nis_mean": min(nis) if nis else None,
        "max_nis_mean": max(nis) if nis else None,
        # ... its position and rotation blocks (3 dof each)
        "min_nis_position_mean": min(vals("nis_position_mean"), default=None),
        "max_nis_position_mean": max(vals("nis_position_mean"), default=None),
        "min_nis_rotation_mean": min(vals("nis_rotation_mean"), default=None),
        "max_nis_rotation_mean": max(vals("nis_rotation_mean"), default=None),
        "min_scale_nees_mean": min(nees) if nees else None,
        "max_scale_nees_mean": max(nees) if nees else None,
        "max_ate_ratio": max(ratios("ate_se3_m", "vo_ate_sim3_m"), default=None),
        # ... the causal records only (no replay of the initialisation window), and from 10 s
        # after the filter start against the VO's Sim(3) ATE over the same poses
        "max_ate_ratio_causal": max(ratios("ate_se3_causal_m", "vo_ate_sim3_m"), default=None),
        "max_ate_ratio_after_10s": max(ratios("ate_se3_after_10s_m", "vo_ate_sim3_after_10s_m"),
                                       default=None),
        "max_ate_se3_m": max(vals("ate_se3_m")) if vals("ate_se3_m") else None,
        "vo_ate_sim3_m": vals("vo_ate_sim3_m")[0] if vals("vo_ate_sim3_m") else None,
    } | _mean_unit_summary(results)


def _mean_unit_summary(results: Sequence[CaseResult]) -> dict[str, Any]:
    """Summarise the unit-wander model's mean against the truth (None without the model)."""
    fe = [r.metrics.get("mean_scale_final_error") for r in results]
    if not results or any(v is None for v in fe):
        return dict.fromkeys(("max_mean_scale_final_error", "max_mean_scale_t_within_5pct",
                              "min_mean_scale_sigma_coverage", "max_mean_scale_nees_mean"))
    t5 = [r.metrics.get("mean_scale_t_within_5pct") for r in results]
    return {
        "max_mean_scale_final_error": max(r.metrics["mean_scale_final_error"] for r in results),
        "max_mean_scale_t_within_5pct": _finite_or_none(max(
            math.inf if v is None else v for v in t5)),
        "min_mean_scale_sigma_coverage": min(r.metrics["mean_scale_sigma_coverage"]
                                             for r in results),
        "max_mean_scale_nees_mean": max(r.metrics["mean_scale_nees_mean"] for r in results),
    }


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None
