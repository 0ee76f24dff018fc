"""vio_sweep: the thesis' 42-case scale protocol (true scales x initial offsets) in one command."""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

from tqdm import tqdm

from vio_ros.core.evaluation.plots import sweep_plot
from vio_ros.core.evaluation.sweep import (
    DEFAULT_OFFSETS,
    DEFAULT_TRUE_SCALES,
    SweepCase,
    run_sweep,
    summarize,
)
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import atomic_write
from vio_ros.core.options import MAX_SCALE
from vio_ros.tools.common import add_input_args, cli, jsonable, load_inputs, load_options

COLUMNS = ["vo_scale", "offset", "true_scale", "initial_scale", "final_scale",
           "final_scale_error", "scale_rms_error_abs", "t_within_5pct", "t_within_2pct",
           "sigma_coverage", "sigma_coverage_after_t5", "scale_nees_mean", "ate_se3_m",
           "ate_posyaw_m", "vo_ate_sim3_m", "ate_se3_causal_m", "ate_se3_after_10s_m",
           "vo_ate_sim3_after_10s_m", "updates", "rejected_updates", "reanchors",
           "nis_mean", "nis_position_mean", "nis_rotation_mean", "init_delay_s",
           "scale_restarted", "truth_speed_jumps", "truth_held_rates",
           "truth_first_speed_jump_s", "mean_scale_final_error", "mean_scale_t_within_5pct",
           "mean_scale_sigma_coverage", "mean_scale_nees_mean", "vo_time_offset_s",
           "runtime_s"]


def _floats(text: str, name: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise DataError(name, f"{text!r} is not a comma-separated list of numbers") from None
    if not vals or any(not 0.0 < v <= MAX_SCALE for v in vals):  # (nan fails too)
        raise DataError(name, f"{text!r}: need positive numbers, at most {MAX_SCALE:g}")
    return vals


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_sweep", description=__doc__)
    add_input_args(p)
    p.add_argument("--true-scales", default=",".join(f"{v:g}" for v in DEFAULT_TRUE_SCALES))
    p.add_argument("--offsets", default=",".join(f"{v:g}" for v in DEFAULT_OFFSETS))
    p.add_argument("--initial-scale", choices=["offset", "auto"], default="offset",
                   help="'auto': lambda0 from VO-IMU alignment, no offsets")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    return p


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    scales = _floats(args.true_scales, "--true-scales")
    offsets = _floats(args.offsets, "--offsets")
    options = load_options(args.config)
    inputs = load_inputs(args)
    if inputs.gt is None:
        raise DataError("--gt", "vio_sweep needs ground truth")
    if args.initial_scale == "auto":
        cases = [SweepCase(s, None) for s in scales]
    else:
        cases = [SweepCase(s, o) for s in scales for o in offsets]
    with tqdm(total=len(cases), desc="vio_sweep", unit="case") as bar:
        results = run_sweep(inputs, options, cases, max(1, args.jobs), bar.update)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(out / "summary.csv") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in results:
            w.writerow(["" if r.metrics.get(c) is None else r.metrics.get(c) for c in COLUMNS])
    summary = summarize(results)
    with atomic_write(out / "summary.json") as fh:
        json.dump(jsonable(summary), fh, indent=2)
        fh.write("\n")
    labels = [f"×{r.case.vo_scale:g}" + ("" if r.case.offset is None else f" @{r.case.offset:g}")
              for r in results]
    sweep_plot([(label, r.t, r.rel_error) for label, r in zip(labels, results)],
               out / "convergence.png")
    print(json.dumps(jsonable(summary), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
