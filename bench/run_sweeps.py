"""
make sweeps: the acceptance sweeps on the shared real data.

EuRoC V1_02 and KITTI 00, each with the 42 offset cases and with automatic lambda0 (6 cases):
the thesis' protocol. With s = ln(lambda) and a VO noise proportional to lambda, its six true
scales give identical relative errors, so the 42 cases are 7 experiments (each summary counts
them: ``independent_experiments``). The ``*_variety`` sweeps hold independent experiments:
segments that start at several times of each sequence (mid-drive, no standstill) and, for the
synthesised KITTI IMU, several noise seeds; each with the 7 offsets and automatic lambda0.
The ``*_imu_clock`` sweeps are the variety's seed-0 segments with the VO moved onto the IMU's
clock by its own estimate (:func:`clock_inputs`: S-PTAM's poses are stamped 113 ms early).
``kitti_clean`` holds the windows of KITTI 00 whose truth is free of its own flaws (held
angular rates, speed jumps: :func:`vio_ros.core.evaluation.truth.clean_windows`), which the
synthesised IMU would inherit, for the three seeds (:func:`clean_inputs`).

Writes build/sweeps/<name>/{summary.json,summary.csv,convergence.png} and prints a table of the
acceptance criteria, every case: final error < 2 %, t_within_5pct <= 10 s, 3 sigma coverage from
the filter start >= 0.95, ATE_se3 <= 1.5 x the VO oracle's, NIS mean in [3, 12] (6 dof).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from vio_ros.core.evaluation.fusion import FusionInputs, segment, with_vo_clock
from vio_ros.core.evaluation.plots import sweep_plot
from vio_ros.core.evaluation.sweep import (
    DEFAULT_OFFSETS,
    DEFAULT_TRUE_SCALES,
    SweepCase,
    run_sweep,
    summarize,
)
from vio_ros.core.evaluation.truth import clean_windows
from vio_ros.core.io.formats import atomic_write
from vio_ros.tools.common import cli, jsonable, load_options
from vio_ros.tools.datasets import euroc_v102, kitti00
from vio_ros.tools.vio_sweep import COLUMNS


def check(s: dict[str, object]) -> dict[str, bool]:
    """Check the acceptance criteria of the foundation issue."""
    def num(k: str) -> float:
        v = s.get(k)
        return float("inf") if v is None else float(v)  # type: ignore[arg-type]

    mean = {} if s.get("max_mean_scale_final_error") is None else {
        # with the unit-wander model: its mean unit against the one-scale truth
        "mean_final<2%": num("max_mean_scale_final_error") < 0.02,
        "mean_max_t5<=10s": num("max_mean_scale_t_within_5pct") <= 10.0,
        "mean_coverage>=0.95": -num("min_mean_scale_sigma_coverage") <= -0.95,
    }
    return mean | {
        "final<2%": num("max_final_scale_error") < 0.02,
        # every case (issue 13), not the median
        "max_t5<=10s": num("max_t_within_5pct") <= 10.0,
        "coverage_from_init>=0.95": -num("min_sigma_coverage") <= -0.95,
        "ate<=1.5xVO": num("max_ate_ratio") <= 1.5,
        "nis_mean_in_[3,12]": s.get("min_nis_mean") is not None
        and num("min_nis_mean") >= 3.0 and num("max_nis_mean") <= 12.0,
    }


def variety_inputs(dataset: str, inputs: FusionInputs,
                   seeds: tuple[int, ...] = (0, 1, 2)) -> list[tuple[str, FusionInputs]]:
    """Independent experiments: segments from several start times; KITTI also IMU ``seeds``."""
    if dataset == "euroc":  # 35 s of IMU with the estimator's poses: 3 starts, to the end
        return [(f"from {t:g} s", segment(inputs, t, None)) for t in (0.0, 5.0, 10.0)]
    out = []
    for seed in seeds:
        full = inputs if seed == 0 else kitti00(seed=seed)
        for t in (0.0, 150.0, 300.0):
            out.append((f"seed {seed} from {t:g} s", segment(full, t, 150.0)))
    return out


CLEAN_WINDOW_S = 120.0  # a clean window's length: KITTI 00 has two flawless stretches this long


def clean_inputs(inputs: FusionInputs, seeds: tuple[int, ...] = (0, 1, 2),
                 duration_s: float = CLEAN_WINDOW_S) -> list[tuple[str, FusionInputs]]:
    """
    Return KITTI 00's windows of ``duration_s`` [s] free of the truth's flaws, per IMU seed.

    The windows come from the truth alone (:func:`clean_windows`: no held angular rate, no
    speed jump within 1 s), not from any result; ``inputs`` is seed 0.
    """
    gt = inputs.gt
    assert gt is not None
    t0 = max(int(inputs.imu.t_ns[0]), int(inputs.vo.t_ns[0]))  # as segment() counts
    starts = [(int(gt.t_ns[0]) - t0) * 1e-9 + w for w in clean_windows(gt, duration_s)]
    out = []
    for seed in seeds:
        full = inputs if seed == 0 else kitti00(seed=seed)
        for t in starts:
            out.append((f"seed {seed} from {t:.1f} s", segment(full, t, duration_s)))
    return out


def clock_inputs(dataset: str, inputs: FusionInputs
                 ) -> tuple[list[tuple[str, FusionInputs]], dict[str, float | None]]:
    """
    Return the variety's segments (seed 0) on the IMU's clock, each by its own VO-clock estimate.

    KITTI 00's S-PTAM poses are stamped 113 ms early against the IMU synthesised from the
    truth (:func:`vio_ros.core.calibration.vo_clock`); the other sweeps take the stamps as
    given. Returns the segments and each one's estimated offset [s] (None: not reliable, the
    segment kept as it is).
    """
    out, offsets = [], {}
    for label, seg in variety_inputs(dataset, inputs, seeds=(0,)):
        moved, est = with_vo_clock(seg)
        offsets[label] = est.time_offset_s if est is not None and est.reliable else None
        out.append((label, moved))
    return out, offsets


def main(argv: list[str] | None = None) -> int:
    """Run the sweeps."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="build/sweeps")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--only", choices=["euroc", "kitti"])
    ap.add_argument("--config", help="options YAML (as vio_fuse's --config; default: defaults)")
    args = ap.parse_args(argv)
    options = load_options(args.config)
    out = Path(args.out)
    offsets = [SweepCase(s, o) for s in DEFAULT_TRUE_SCALES for o in DEFAULT_OFFSETS]
    auto = [SweepCase(s, None) for s in DEFAULT_TRUE_SCALES]
    variety = [SweepCase(1.0, o) for o in DEFAULT_OFFSETS] + [SweepCase(1.0, None)]
    table = {}
    for dataset, loader in (("euroc", euroc_v102), ("kitti", kitti00)):
        if args.only and args.only != dataset:
            continue
        inputs = loader()
        clocked, clock_offsets = clock_inputs(dataset, inputs)
        sweeps: list[tuple[str, list[tuple[str, FusionInputs]], list[SweepCase]]] = [
            ("offsets", [("all", inputs)], offsets), ("auto", [("all", inputs)], auto),
            ("variety", list(variety_inputs(dataset, inputs)), variety),
            ("imu_clock", clocked, variety)]
        if dataset == "kitti":
            sweeps.append(("clean", clean_inputs(inputs), variety))
        for mode, segments, cases in sweeps:
            name = f"{dataset}_{mode}"
            t = time.perf_counter()
            results = []
            for label, seg in segments:
                for r in run_sweep(seg, options, cases, args.jobs):
                    r.metrics["segment"] = label
                    results.append(r)
            wall = time.perf_counter() - t
            s = summarize(results)
            s["segments"] = [label for label, _ in segments]
            if mode == "imu_clock":  # t_imu = t_vo + offset, per segment
                s["vo_time_offset_s"] = clock_offsets
            s["wall_s"] = wall
            d = out / name
            d.mkdir(parents=True, exist_ok=True)
            with atomic_write(d / "summary.json") as fh:
                json.dump(jsonable(s), fh, indent=2)
            with atomic_write(d / "summary.csv") as fh:
                cols = ["segment", *COLUMNS]
                fh.write(",".join(cols) + "\n")
                for r in results:
                    fh.write(",".join("" if r.metrics.get(c) is None else str(r.metrics[c])
                                      for c in cols) + "\n")
            sweep_plot([(f"{r.metrics['segment']} x{r.case.vo_scale:g} @{r.case.offset}", r.t,
                         r.rel_error)
                        for r in results], d / "convergence.png")
            table[name] = (s, check(s))
            print(f"{name}: {json.dumps(jsonable(s))}", flush=True)
    print()
    for name, (_s, ok) in table.items():
        print(f"{name:15s} " + "  ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in ok.items()))
    print()
    for name, (s, _ok) in table.items():  # which cases the truth itself makes slow
        print(f"{name:15s} cases whose truth jumps in speed in the first 30 s: "
              f"{s.get('cases_truth_jump_first_30s')}; slowest t5 among the others: "
              f"{s.get('max_t_within_5pct_without_truth_jump')} s")
    print()
    for name, (s, _ok) in table.items():  # where the fused ATE's excess lies
        print(f"{name:15s} largest fused ATE / VO oracle: every record "
              f"{_fmt(s.get('max_ate_ratio'))}, causal records "
              f"{_fmt(s.get('max_ate_ratio_causal'))}, "
              f"from 10 s after the filter start {_fmt(s.get('max_ate_ratio_after_10s'))}")
    return 0


def _fmt(v: object) -> str:
    return "-" if v is None else f"{float(v):.2f}"  # type: ignore[arg-type]


if __name__ == "__main__":
    raise SystemExit(cli(main, "run_sweeps")())
