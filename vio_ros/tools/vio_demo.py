"""
vio_demo: the fusion on a simulated drive the project generates itself.

Builds a 90 s car drive, synthesises a noisy MEMS IMU along it, simulates a drifting-free but noisy
VO black box with an unknown scale (lambda = 2.5 VO units per metre) in an arbitrary frame, runs
the filter with automatic lambda initialisation, prints the scale convergence and writes the same
files and plots as vio_fuse.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vio_ros.core.evaluation.fusion import (
    FusionInputs,
    fused_span,
    metrics,
    run_fusion,
    true_scale,
)
from vio_ros.core.evaluation.plots import fusion_plots
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.options import ImuNoise, PipelineOptions
from vio_ros.core.sim.imu_synth import (
    SynthOptions,
    VoSimOptions,
    builtin_drive,
    forward_camera_T_BS,
    simulate_vo,
    synthesize_imu,
)
from vio_ros.tools.args import finite_float, seed_int
from vio_ros.tools.common import cli, write_outputs


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_demo", description=__doc__)
    p.add_argument("--out", default="build/demo")
    p.add_argument("--duration", type=finite_float, default=90.0, help="drive length [s]")
    p.add_argument("--scale", type=finite_float, default=2.5, help="true VO scale [VO units / m]")
    p.add_argument("--seed", type=seed_int, default=0)
    return p


def simulated_inputs(duration: float, scale: float, seed: int) -> FusionInputs:
    """IMU (200 Hz, noisy MEMS with biases), VO (10 Hz) and truth along the built-in drive."""
    noise = ImuNoise()
    body = builtin_drive(duration, 200.0, seed)
    imu, truth = synthesize_imu(body, noise, SynthOptions(
        rate_hz=200.0, seed=seed, initial_accel_bias=0.05, initial_gyro_bias=0.002))
    T_BS = forward_camera_T_BS(np.array([1.2, 0.0, 1.5]))  # on the cab roof
    vo = simulate_vo(truth, T_BS, VoSimOptions(scale=scale, seed=seed + 1))
    return FusionInputs(imu, vo, CameraConfig(T_BS=T_BS), noise, truth, "simulated IMU",
                        "simulated VO")


def secs(v: float | None) -> str:
    """Format a duration in seconds, or "never"."""
    return "never" if v is None else f"{v:.1f} s"


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    inputs = simulated_inputs(args.duration, args.scale, args.seed)
    result = run_fusion(inputs, PipelineOptions())
    m = metrics(result, inputs)
    out = Path(args.out)
    write_outputs(out, result, m)
    lam = true_scale(inputs.vo, inputs.gt, inputs.camera, fused_span(inputs)) \
        if inputs.gt is not None else None
    fusion_plots(result, inputs, out, lam)
    print(f"vio_demo: simulated drive {m['path_length_m']:.0f} m, {args.duration:.0f} s; "
          f"true lambda {m['true_scale']:.4f}")
    print(f"  automatic lambda0 = {m['initial_scale']:.4f} after {m['init_delay_s']:.1f} s")
    first = result.pipeline.first_vo_ns or 0
    for r in result.records:
        if r.replayed:
            continue
        t = (r.t_ns - first) * 1e-9
        if abs(t - round(t / 10.0) * 10.0) < 0.05:
            print(f"  t = {t:5.1f} s  lambda = {r.scale:.4f} ± {3 * r.scale_sigma:.4f} (3σ)  "
                  f"error {100 * abs(r.scale / m['true_scale'] - 1):.2f} %")
    print(f"  final error {100 * m['final_scale_error']:.2f} %, within 5 % after "
          f"{secs(m['t_within_5pct'])}, within 2 % after {secs(m['t_within_2pct'])}, "
          f"ATE {m['ate_se3_m']:.3f} m -> {out}/ (scale.png, topview.png, ...)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
