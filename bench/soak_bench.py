"""
make soak: vio_node on 30 minutes of a haul truck's shuttle, replayed from a separate process.

The drive is :func:`shuttle_drive`: each 60 s lap goes 120 m out, stops, and comes back in
reverse, so one lap of rendered 640x480 frames (20 Hz) serves every lap; the IMU (200 Hz, MEMS
noise and bias random walks) is synthesised over the whole duration. Both go into an mcap bag
that ``vio_replay --rate R`` (a child process) plays into vio_node (this process). Measured
(``build/soak.json``, merged into ``build/bench.json`` under ``soak``):

- RSS after the warm-up (the first ``--warmup`` s of data) and its growth to the end [MB];
- IMU messages and frames received against those in the bag, frames the VO queue dropped;
- latency p50/p95/p99/max over every VO update (image arrival to the first odometry message
  that includes it) [ms], and the longest gap between odometry stamps [s];
- per lap, the fused path's closure (the truck is back at the same pose: truth 0 m) and its
  out-leg distance against the truth (120 m);
- the CPU use of both processes.

Acceptance (issue 14): RSS growth < 50 MB, 0 IMU messages dropped, p99 < 100 ms.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rclpy.parameter import Parameter

from vio_ros.core.options import ImuNoise
from vio_ros.core.sim.imu_synth import (
    SynthOptions,
    shuttle_drive,
    shuttle_road,
    synthesize_imu,
)
from vio_ros.core.sim.renderer import ImageEffects
from vio_ros.core.sim.world import StreetOptions
from vio_ros.tools.vio_simulate import default_camera, frame_renderer, load_photos

LAP_S = 60.0
DISTANCE_M = 120.0
STANDSTILL_S = 4.0
CAMERA_HZ = 20.0
IMU_HZ = 200.0


def build(out: Path, duration_s: float, seed: int) -> tuple[Path, list[Parameter], int]:
    """Render one lap, synthesise the IMU, write the bag; return it, the node's params, t0."""
    from bench.node_replay import write_bag

    config = default_camera(CAMERA_HZ, "vga")
    lap = shuttle_drive(LAP_S + 1.0, IMU_HZ, LAP_S, DISTANCE_M, STANDSTILL_S)
    render = frame_renderer(lap, config, "street", load_photos("auto"),
                            ImageEffects(noise_sigma=1.0, seed=seed), StreetOptions(),
                            world_path=shuttle_road(LAP_S, DISTANCE_M, STANDSTILL_S))
    period_ns = round(1e9 / CAMERA_HZ)
    n_lap = round(LAP_S * CAMERA_HZ)
    t0 = int(lap.t_ns[0])
    first = t0 + 100_000_000
    t_wall = time.monotonic()
    images = [render(first + k * period_ns) for k in range(n_lap)]
    print(f"soak: rendered one lap, {n_lap} frames in {time.monotonic() - t_wall:.0f} s",
          file=sys.stderr)
    body = shuttle_drive(duration_s + 1.0, IMU_HZ, LAP_S, DISTANCE_M, STANDSTILL_S)
    noise = ImuNoise()
    noise.rate_hz = IMU_HZ
    imu, _ = synthesize_imu(body, noise, SynthOptions(
        rate_hz=IMU_HZ, seed=seed, initial_accel_bias=0.05, initial_gyro_bias=0.002))
    n_frames = int((duration_s - 0.2) * CAMERA_HZ)
    frames = ((first + k * period_ns, images[k % n_lap]) for k in range(n_frames))
    bag = out / "bag"
    if bag.exists():
        shutil.rmtree(bag)
    t_wall = time.monotonic()
    counts = write_bag(bag, imu, noise, frames)
    size_gb = sum(f.stat().st_size for f in bag.iterdir()) / 1e9
    print(f"soak: bag {counts} ({size_gb:.1f} GB) in {time.monotonic() - t_wall:.0f} s",
          file=sys.stderr)
    T = config.T_BS
    params = [Parameter("camera.T_BS", value=[float(v) for v in T.reshape(-1)]),
              Parameter("camera.intrinsics", value=[float(v) for v in config.intrinsics]),
              Parameter("camera.resolution", value=list(config.resolution)),
              Parameter("imu.rate_hz", value=IMU_HZ)]
    return bag, params, t0


def laps(marked: list[tuple[int, list[float]]], t0: int) -> dict[str, Any]:
    """Closure and out-leg distance of every complete lap, from the marked positions."""
    at = {round((t - t0) * 1e-9, 3): np.array(p) for t, p in marked}
    closure, distance = [], []
    n = 1  # lap 0 holds the start, before the VO-IMU alignment starts the filter's frame
    while True:
        a, b = at.get(n * LAP_S + 2.0), at.get(n * LAP_S + 0.5 * LAP_S + 2.0)
        c = at.get((n + 1) * LAP_S + 2.0)
        if a is None or b is None or c is None:
            break
        closure.append(float(np.linalg.norm(c - a)))
        distance.append(float(np.linalg.norm(b - a)) / DISTANCE_M - 1.0)
        n += 1
    return {"laps": len(closure), "lap_closure_m": closure, "lap_distance_rel_error": distance,
            "lap_closure_m_max": max(closure) if closure else None,
            "lap_distance_rel_error_max_abs": max(map(abs, distance)) if distance else None}


def run(duration_s: float, rate: float, warmup_s: float, out: Path, seed: int = 7,
        keep_bag: bool = False) -> dict[str, Any]:
    """Build the bag, replay it into the node, and return the measurements."""
    from bench.node_replay import replay_into_node

    out.mkdir(parents=True, exist_ok=True)
    bag, params, t0 = build(out, duration_s, seed)
    n_laps = int(duration_s // LAP_S)
    # standstills: at the start (2 s into a lap) and at the far end (2 s into the stop)
    marks = [t0 + int((n * LAP_S + dt) * 1e9) for n in range(n_laps + 1)
             for dt in (2.0, 0.5 * LAP_S + 2.0)]

    def show(s: dict[str, float]) -> None:
        print(f"soak: {s['wall_s']:6.0f} s wall, RSS {s['rss_mb']:.0f} MB, "
              f"IMU {s['imu']:.0f}, images {s['images']:.0f}", file=sys.stderr, flush=True)

    try:
        res = replay_into_node(bag, params, rate, sample_every_s=10.0, on_sample=show,
                               marks_ns=marks)
        with open(bag / "metadata.yaml") as f:
            meta = f.read()
    finally:
        if not keep_bag:
            shutil.rmtree(bag, ignore_errors=True)
    info = yaml.safe_load(meta)["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"]: int(t["message_count"])
              for t in info["topics_with_message_count"]}
    warm = [s for s in res["samples"] if s["wall_s"] * rate >= warmup_s]
    rss_warm = warm[0]["rss_mb"] if warm else None
    res.update({
        "data_duration_s": duration_s,
        "replay_rate": rate,
        "warmup_s": warmup_s,
        "imu_in_bag": topics["/imu"],
        "images_in_bag": topics["/image"],
        "imu_dropped": topics["/imu"] - res["imu_received"],
        "images_lost_in_transport": topics["/image"] - res["images_received"],
        "rss_mb_after_warmup": rss_warm,
        "rss_mb_end": res["samples"][-1]["rss_mb"] if res["samples"] else None,
        "rss_growth_mb": (max(s["rss_mb"] for s in warm) - rss_warm) if warm else None,
        **laps(res.pop("marked_positions"), t0),
    })
    res["pass"] = {
        "rss_growth_below_50_mb": res["rss_growth_mb"] is not None and res["rss_growth_mb"] < 50,
        "no_imu_dropped": res["imu_dropped"] == 0,
        "latency_p99_below_100_ms": res["latency_ms_p99"] < 100.0,
    }
    return res


def main(argv: list[str] | None = None) -> int:
    """Entry point: write build/soak.json and merge it into build/bench.json."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=1800.0, help="data to replay [s]")
    ap.add_argument("--rate", type=float, default=2.0, help="replay speed factor")
    ap.add_argument("--warmup", type=float, default=300.0, help="data before the RSS baseline [s]")
    ap.add_argument("--out", default="build/soak", help="work folder (the bag goes here)")
    ap.add_argument("--bench-json", default="build/bench.json")
    ap.add_argument("--keep-bag", action="store_true")
    args = ap.parse_args(argv)
    res = run(args.duration, args.rate, args.warmup, Path(args.out), keep_bag=args.keep_bag)
    out = Path(args.out) / "soak.json"
    out.write_text(json.dumps(res, indent=2) + "\n")
    bench = Path(args.bench_json)
    merged = json.loads(bench.read_text()) if bench.exists() else {}
    merged["soak"] = {k: v for k, v in res.items() if k != "samples"}
    bench.parent.mkdir(parents=True, exist_ok=True)
    bench.write_text(json.dumps(merged, indent=2) + "\n")
    for k, v in res.items():
        if k not in ("samples", "lap_closure_m", "lap_distance_rel_error"):
            print(f"{k:34s} {v}")
    print(f"-> {out}, {bench} (soak)")
    return 0 if all(res["pass"].values()) else 1


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "soak_bench")())
