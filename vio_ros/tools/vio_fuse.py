"""vio_fuse: fuse an IMU file with a VO trajectory file; write trajectory, scale, metrics, plots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from vio_ros.core.evaluation.fusion import fused_span, metrics, run_fusion, scaled, true_scale
from vio_ros.core.evaluation.plots import fusion_plots
from vio_ros.core.evaluation.vo import drift_rates, increment_noise
from vio_ros.core.io.errors import DataError
from vio_ros.core.options import scale_problem
from vio_ros.core.pipeline import FusionPipeline, Phase
from vio_ros.tools.args import finite_float, initial_scale
from vio_ros.tools.common import (
    add_input_args,
    cli,
    load_inputs,
    load_options,
    print_truth_notes,
    write_outputs,
)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_fuse", description=__doc__)
    add_input_args(p)
    p.add_argument("--vo-scale", type=finite_float, default=1.0,
                   help="multiply the VO positions by S (sets the true scale, thesis protocol)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--initial-scale", type=initial_scale, default=None,
                   help="lambda0 [VO units per metre], or 'auto' (VO-IMU alignment)")
    g.add_argument("--initial-scale-offset", type=finite_float,
                   help="lambda0 = K x true lambda (needs --gt)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    return p


MAX_OFFSET = 1e3  # --initial-scale-offset: lambda0 at most this many times the true scale [-]


def resolve_initial_scale(args: argparse.Namespace, lam_true: float | None) -> float:
    """lambda0 from the flags; 0 means automatic."""
    if args.initial_scale_offset is not None:
        if lam_true is None:
            raise DataError("--initial-scale-offset", "needs --gt to know the true scale")
        if not 0.0 < args.initial_scale_offset <= MAX_OFFSET:
            raise DataError("--initial-scale-offset", f"{args.initial_scale_offset}: must be "
                                                      f"> 0 and at most {MAX_OFFSET:g}")
        return float(args.initial_scale_offset * lam_true)
    return 0.0 if args.initial_scale is None else float(args.initial_scale)  # 'auto': 0.0


def _num(v: float | None, fmt: str, unit: str = "") -> str:
    return "n/a" if v is None else f"{v:{fmt}}{unit}"


def summary_line(m: dict[str, Any], lam_true: float | None) -> str:
    """Return one human-readable line of the run's metrics (None values print as n/a)."""
    line = (f"vio_fuse: {m['updates']} updates, {m['rejected_updates']} rejected, "
            f"final lambda = {_num(m.get('final_scale'), '.4f')}")
    if lam_true is not None:
        err = m.get("final_scale_error")
        line += (f", true {lam_true:.4f}, error {_num(None if err is None else 100 * err, '.2f')}"
                 f" %, within 5 % after {_num(m.get('t_within_5pct'), '.1f', ' s')}, "
                 f"ATE {_num(m.get('ate_se3_m'), '.3f', ' m')}")
    return line


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    problem = scale_problem(args.vo_scale)
    if problem is not None:
        raise DataError("--vo-scale", problem)
    options = load_options(args.config)
    inputs = load_inputs(args)
    lam_true = (true_scale(scaled(inputs.vo, args.vo_scale), inputs.gt, inputs.camera,
                           fused_span(inputs))
                if inputs.gt is not None else None)
    options.init.initial_scale = resolve_initial_scale(args, lam_true)
    result = run_fusion(inputs, options, args.vo_scale)
    m = metrics(result, inputs)
    if inputs.gt is not None:  # the VO's drift, for filter.vision_rollpitch/scale_random_walk
        m.update(drift_rates(inputs.vo, inputs.gt, inputs.camera))
        # its increments' errors over the span fused, for filter.vo_increment_sigma_*
        m.update(increment_noise(inputs.vo, inputs.gt, inputs.camera, fused_span(inputs)))
    out = Path(args.out)
    write_outputs(out, result, m)
    if not args.no_plots:
        fusion_plots(result, inputs, out, lam_true)
    print(summary_line(m, lam_true) + f" -> {out}")
    print_truth_notes("vio_fuse", m, options.filter)
    warn_started_at_end("vio_fuse", result.pipeline)
    if result.pipeline.phase is not Phase.RUNNING:
        print(f"vio_fuse: warning: the filter never initialised ({result.pipeline.phase.value}): "
              f"the VO ({len(result.vo)} poses) never showed enough motion for "
              "the alignment; the outputs hold no estimate", file=sys.stderr)
        return 1
    return 0


def warn_started_at_end(prog: str, pipe: FusionPipeline) -> None:
    """Say on stderr when the filter was started only at the end of the data (pipe.finish)."""
    a = pipe.alignment
    if not pipe.started_at_end or a is None:
        return
    print(f"{prog}: warning: the VO-IMU alignment never reached its target precision "
          f"({100 * pipe.options.init.align_target_rel_sigma:.0f} %); the filter was started at "
          f"the end of the data from the whole window: lambda0 {a.scale:.4g} +- "
          f"{100 * a.rel_sigma:.0f} %", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
