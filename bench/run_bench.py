"""make bench: filter, VO, pipeline and node speed, the EuRoC V1_02 sweep -> build/bench.json."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from vio_ros.core import measurement
from vio_ros.core.eskf import Eskf, ImuSample
from vio_ros.core.evaluation.fusion import run_fusion
from vio_ros.core.evaluation.sweep import (
    DEFAULT_OFFSETS,
    DEFAULT_TRUE_SCALES,
    SweepCase,
    run_sweep,
    summarize,
)
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import FilterOptions, ImuNoise, PipelineOptions
from vio_ros.core.state import NominalState
from vio_ros.core.threads import limit_blas_threads
from vio_ros.tools.datasets import data_dir, euroc_v102
from vio_ros.tools.vio_demo import simulated_inputs


def bench_propagate(n: int = 40_000, repeats: int = 5) -> float:
    """Median microseconds per Eskf.propagate (200 Hz samples, default options)."""
    rng = np.random.default_rng(0)
    g = np.array([0.0, 0.0, 9.81])
    samples = [ImuSample(k * 5_000_000, rng.normal(0, 0.1, 3), rng.normal(0, 0.5, 3) + g)
               for k in range(n + 1)]
    times = []
    for _ in range(repeats):
        f = Eskf(FilterOptions(), ImuNoise())
        f.initialize(samples[0], NominalState(), f.default_sigmas(0.2))
        t = time.perf_counter()
        for s in samples[1:]:
            f.propagate(s)
        times.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(times)


def bench_update(n: int = 2000) -> float:
    """Median microseconds per VO pose update (Joseph form, gate, inject)."""
    f = Eskf(FilterOptions(), ImuNoise())
    s0 = ImuSample(0, np.zeros(3), np.array([0, 0, 9.81]))
    f.initialize(s0, NominalState(), f.default_sigmas(0.2))
    p, q = measurement.predict(f.x)
    times = []
    for _ in range(n):
        t = time.perf_counter()
        f.update_pose(PoseMeasurement(0, p + 0.001, q))
        times.append((time.perf_counter() - t) * 1e6)
    return statistics.median(times)


def bench_malaga_to_bag() -> float:
    """Left images per second converted (800x600 JPEG -> mono8 Image) on a generated extract."""
    import argparse as ap
    import tempfile

    from vio_ros.core.sim.imu_synth import SynthOptions, builtin_drive, synthesize_imu
    from vio_ros.core.sim.malaga_writer import write_malaga_extract
    from vio_ros.tools import malaga_to_bag

    with tempfile.TemporaryDirectory() as d:
        body = builtin_drive(20.0, 100.0, seed=1)
        imu, truth = synthesize_imu(body, ImuNoise(), SynthOptions(rate_hz=100.0))
        root = write_malaga_extract(Path(d), "malaga-bench-extract", truth, imu,
                                    image_rate_hz=20.0, stereo=False)
        args = malaga_to_bag.build_parser().parse_args([str(root), "-o", f"{d}/bag"])
        assert isinstance(args, ap.Namespace)
        t = time.perf_counter()
        counts = malaga_to_bag.convert(args)
        return counts["/camera/image_raw"] / (time.perf_counter() - t)


def bench_render(frames: int = 120) -> dict[str, float]:
    """
    Time the simulator's street renders (frames per second, one thread; the tests' fixtures).

    The Málaga camera (800x600, photo textures) and a GoPro-like fisheye (854x480, rendered
    wider as a pinhole, then distorted), along the first 12 s of the built-in drive.
    """
    from bench.calibration_bench import FISHEYE
    from vio_ros.core.sim.imu_synth import builtin_drive
    from vio_ros.tools import vio_simulate

    body = builtin_drive(12.0, 200.0, seed=1)
    t_ns = np.linspace(body.t_ns[0], body.t_ns[-1], frames).astype(np.int64)
    out: dict[str, float] = {}
    for name, cam, texture in (("malaga_photo", vio_simulate.default_camera(20.0), "photo"),
                               ("fisheye_procedural", FISHEYE, "procedural")):
        render = vio_simulate.frame_renderer(body, cam, "street",
                                             vio_simulate.load_photos(texture))
        t = time.perf_counter()
        for k in t_ns:
            render(int(k))
        out[f"render_{name}_frames_per_s"] = frames / (time.perf_counter() - t)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks and write the JSON (BLAS on one thread, as the tools and the node)."""
    limit_blas_threads()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="build/bench.json")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    res: dict[str, object] = {}
    res["eskf_propagate_us"] = bench_propagate()
    res["imu_samples_per_s"] = 1e6 / float(res["eskf_propagate_us"])  # type: ignore[arg-type]
    res["eskf_update_us"] = bench_update()
    sim = simulated_inputs(90.0, 2.5, 0)
    t = time.perf_counter()
    run_fusion(sim, PipelineOptions())
    wall = time.perf_counter() - t
    res["pipeline_imu_samples_per_s"] = len(sim.imu) / wall
    res["pipeline_realtime_factor_sim_drive"] = 90.0 / wall
    if (data_dir() / "euroc_v102" / "imu0.csv").exists():
        inputs = euroc_v102()
        cases = [SweepCase(s, o) for s in DEFAULT_TRUE_SCALES for o in DEFAULT_OFFSETS]
        t = time.perf_counter()
        results = run_sweep(inputs, PipelineOptions(), cases, args.jobs)
        res["sweep_euroc_v102_42_cases_wall_s"] = time.perf_counter() - t
        res["sweep_jobs"] = args.jobs
        res["sweep_euroc_v102_summary"] = summarize(results)
    else:
        res["sweep_euroc_v102_42_cases_wall_s"] = None
        print(f"bench: no real data in {data_dir()}: sweep not timed", file=sys.stderr)
    res["malaga_to_bag_images_per_s"] = bench_malaga_to_bag()
    res.update(bench_render())
    from bench import vo_bench

    res.update(vo_bench.run())
    from bench import calibration_bench

    res.update(calibration_bench.run())
    from bench import node_bench

    res.update(node_bench.run())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    for k, v in res.items():
        if not isinstance(v, dict):
            print(f"{k:40s} {v:.3f}" if isinstance(v, float) else f"{k:40s} {v}")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "run_bench")())
