"""
The worlds matrix (part of ``make renders``): the VO and the filter on streets it was not tuned on.

Each case renders the built-in drive (a standstill, then speed changes and turns) through a street
and runs ``vio_run`` on it with the shipped options: ``config/malaga.yaml`` for the Málaga camera
(800x600, f 621 px), the defaults for the 640x480 f 500 px camera. The cases vary, each over its
whole range and in combinations no parameter was tuned on:

- street width (facade to facade) 10-30 m;
- mean speed 5-15 m/s (the drive varies about +-70 % around it);
- camera rate 10 and 20 Hz (10 Hz at 12-15 m/s: 1.2-2.5 m between frames);
- procedural textures and photographs (EuRoC frames from VIO_DATA_DIR);
- the two cameras;
- exposure changes (a per-frame gain random walk) or none.

One row per case and run: the VO's start after the motion starts, its tracked fraction after
that, re-initialisations, Sim(3) ATE, the final lambda error, and the VO's drift against the
truth: its frame's tilt and its unit as random-walk rates (``tilt rw`` / ``unit rw``, 1e-3 per
sqrt(s); the filter assumes 0.1 and 2 by default). Targets (issue 11): start <= 2 s
after the motion, tracked >= 95 % from there on, final lambda error <= 3 %.

Each case runs from several start times inside its standstill (``--starts``, default 0, 0.25,
0.5 and 0.75 s): the same world and motion, but every frame, IMU sample and decision the VO and
the filter make shifts, which is enough to move single results (a rounding-level change in the
BA moved final lambda errors by up to 3.7 points). A case passes only if every run does; the
summary's "worst" is over all runs, and "runs" says how many it rests on (not independent
experiments: the same world and IMU noise). With two starts the matrix passed where four show
the slow, wide VGA street failing from 0.75 s (3.44 %).
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from vio_ros.core.io.formats import atomic_write
from vio_ros.tools import vio_run, vio_simulate
from vio_ros.tools.common import jsonable
from vio_ros.tools.datasets import REPO

STANDSTILL_S = 3.0  # every drive rests this long first [s]


@dataclass(frozen=True)
class World:
    """One case of the matrix."""

    name: str
    camera: str  # "malaga" | "vga"
    rate_hz: float
    speed_mps: float  # mean speed
    width_m: float  # facade to facade
    texture: str  # "procedural" | "photo"
    exposure: float  # per-frame gain random-walk std (0: constant exposure)
    seed: int
    duration_s: float = 33.0


CASES: tuple[World, ...] = (
    World("vga_10hz_12mps_w10_proc", "vga", 10.0, 12.0, 10.0, "procedural", 0.0, 11),
    World("vga_20hz_8mps_w14_proc_exp", "vga", 20.0, 8.0, 14.0, "procedural", 0.02, 12),
    World("vga_20hz_5mps_w30_photo", "vga", 20.0, 5.0, 30.0, "photo", 0.0, 13),
    World("vga_10hz_15mps_w20_photo_exp", "vga", 10.0, 15.0, 20.0, "photo", 0.02, 14),
    World("malaga_20hz_15mps_w20_photo", "malaga", 20.0, 15.0, 20.0, "photo", 0.0, 15),
    World("malaga_10hz_10mps_w30_proc_exp", "malaga", 10.0, 10.0, 30.0, "procedural", 0.02, 16),
    World("malaga_20hz_5mps_w10_proc", "malaga", 20.0, 5.0, 10.0, "procedural", 0.0, 17),
    World("malaga_10hz_12mps_w14_photo_exp", "malaga", 10.0, 12.0, 14.0, "photo", 0.02, 18),
)

TARGETS = {"start_after_motion_s": 2.0, "tracked_after_start": 0.95, "final_scale_error": 0.03}


def config_for(world: World) -> str | None:
    """Return the shipped options for the case's camera (None: the defaults)."""
    return str(REPO / "config" / "malaga.yaml") if world.camera == "malaga" else None


def run_case(world: World, out: Path, keep: bool = False,
             start_s: float = 0.0) -> dict[str, Any]:
    """Render one world (unless ``keep`` finds it), run vio_run from ``start_s``, return its row."""
    data = out / world.name
    if not (keep and (data / "mav0" / "cam0" / "data.csv").exists()):
        args = ["--duration", str(world.duration_s), "--standstill", str(STANDSTILL_S),
                "--speed", str(world.speed_mps), "--street-width", str(world.width_m),
                "--camera", world.camera, "--rate", str(world.rate_hz), "--imu-rate", "200",
                "--texture", world.texture, "--brightness", str(world.exposure),
                "--noise", "1.0", "--seed", str(world.seed), "--out", str(data)]
        if vio_simulate.main(args) != 0:
            raise SystemExit(f"run_worlds: vio_simulate failed for {world.name}")
    run_out = out / (f"{world.name}_run" if start_s == 0.0 else f"{world.name}_run_{start_s:g}s")
    argv = ["--dataset", str(data), "--out", str(run_out), "--quiet", "--no-plots",
            "--start", str(start_s)]
    cfg = config_for(world)
    if cfg:
        argv += ["--config", cfg]
    code = vio_run.main(argv)
    m = json.loads((run_out / "metrics.json").read_text()) if (run_out / "metrics.json").is_file() \
        else {}
    vo = m.get("vo", {})
    first = vo.get("first_tracked_s")
    # the first frame is 0.1 s after the first IMU sample (then start_s later, to within a
    # frame); the drive starts STANDSTILL_S after it
    start = None if first is None else first + 0.1 + start_s - STANDSTILL_S
    row = {"case": asdict(world), "start_s": start_s, "config": cfg or "defaults",
           "exit_code": code,
           "start_after_motion_s": start,
           "tracked_after_start": vo.get("tracked_fraction_after_init"),
           "reinitializations": vo.get("reinitializations"), "maps": vo.get("maps"),
           "relocalizations": vo.get("relocalizations"),
           "vo_ate_sim3_m": m.get("vo_ate_sim3_all_maps_m"),
           "vo_ate_sim3_pct_of_path": m.get("vo_ate_sim3_pct_of_path"),
           "final_scale_error": m.get("final_scale_error"),
           "t_within_5pct_s": m.get("t_within_5pct"), "ate_se3_m": m.get("ate_se3_m"),
           "path_length_m": m.get("path_length_m"), "realtime_factor": m.get("realtime_factor"),
           "vo_ms_per_frame_mean": vo.get("ms_per_frame_mean"),
           # the VO's drift against the truth (evaluation.vo.drift_rates), what the filter's
           # vision_rollpitch_random_walk and scale_random_walk assume
           "vo_tilt_random_walk": m.get("vo_tilt_random_walk"),
           "vo_unit_random_walk": m.get("vo_unit_random_walk")}
    row["checks"] = {
        "start<=2s": start is not None and start <= TARGETS["start_after_motion_s"],
        "tracked>=95%": (row["tracked_after_start"] or 0.0) >= TARGETS["tracked_after_start"],
        "final_lambda<=3%": (row["final_scale_error"] is not None
                             and row["final_scale_error"] <= TARGETS["final_scale_error"]),
    }
    return row


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _milli(v: float | None) -> float | None:
    return None if v is None else 1e3 * v


def table(rows: list[dict[str, Any]]) -> str:
    """One line per case (the issue's table); the drift rates in 1e-3 per sqrt(s)."""
    head = (f"{'case':40s} {'start s':>7s} {'tracked':>7s} {'reinit':>6s} {'VO ATE m':>8s} "
            f"{'ATE %':>6s} {'lambda err':>10s} {'t5 s':>6s} {'tilt rw':>7s} {'unit rw':>7s}  "
            "result")
    lines = [head]
    for r in rows:
        ok = all(r["checks"].values())
        name = r["case"]["name"] + (f" +{r['start_s']:g}s" if r.get("start_s") else "")
        lines.append(
            f"{name:40s} {_fmt(r['start_after_motion_s'], '7.2f')} "
            f"{_fmt(r['tracked_after_start'], '7.1%')} {_fmt(r['reinitializations'], '6d')} "
            f"{_fmt(r['vo_ate_sim3_m'], '8.3f')} {_fmt(r['vo_ate_sim3_pct_of_path'], '6.2f')} "
            f"{_fmt(r['final_scale_error'], '10.2%')} {_fmt(r['t_within_5pct_s'], '6.1f')} "
            f"{_fmt(_milli(r.get('vo_tilt_random_walk')), '7.2f')} "
            f"{_fmt(_milli(r.get('vo_unit_random_walk')), '7.2f')}  "
            + ("PASS" if ok else "FAIL " + ",".join(c for c, v in r["checks"].items() if not v)))
    return "\n".join(lines)


def summarize(rows: list[dict[str, Any]], names: list[str],
              starts: list[float]) -> dict[str, Any]:
    """
    Return worlds.json's content from the run rows (any order) of the cases ``names``.

    Rows sorted by case then start; a case passes only if every one of its runs does; "worst"
    over all runs: the largest start delay, final lambda error, VO ATE and t5 (and how many runs
    never came within 5 %), the smallest tracked fraction. "mean" over all runs: final lambda
    error, VO ATE [% of path] and t5 (of the runs that reached it), and "failed_runs" (any check
    missed): the figures to compare two versions of the code by, since a single run moves with
    any rounding-level change (limiting BLAS to one thread moved the 32 runs' final lambda
    errors by 0.54 points on average, by up to 2.1, and their VO ATE by 0.48-2.0x, while the
    mean error went 1.18 -> 1.28 % and the summed VO ATE 8.09 -> 8.11 %).
    """
    order = {name: i for i, name in enumerate(names)}
    rows = sorted(rows, key=lambda r: (order[r["case"]["name"]], r["start_s"]))

    def largest(key: str) -> Any:
        return max((r[key] for r in rows if r[key] is not None), default=None)

    passed = {n: all(all(r["checks"].values()) for r in rows if r["case"]["name"] == n)
              for n in names}
    worst = {k: largest(k) for k in ("start_after_motion_s", "final_scale_error",
                                     "vo_ate_sim3_pct_of_path", "t_within_5pct_s")}
    worst["never_within_5pct"] = sum(r["t_within_5pct_s"] is None for r in rows)
    worst["tracked_after_start"] = min((r["tracked_after_start"] for r in rows
                                        if r["tracked_after_start"] is not None), default=None)

    def mean(key: str) -> float | None:
        vals = [float(r[key]) for r in rows if r[key] is not None]
        return sum(vals) / len(vals) if vals else None

    means = {k: mean(k) for k in ("final_scale_error", "vo_ate_sim3_pct_of_path",
                                  "t_within_5pct_s")}
    failed = sum(not all(r["checks"].values()) for r in rows)
    return {"cases": rows, "targets": TARGETS, "starts_s": starts,
            "runs": len(rows),  # same worlds and IMU noise, different starts
            "passed": sum(passed.values()), "total": len(names), "worst": worst,
            "mean": means, "failed_runs": failed}


def main(argv: list[str] | None = None) -> int:
    """Render and run every case (two at a time), write worlds.json, print the table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="build/renders/worlds")
    ap.add_argument("--keep", action="store_true", help="reuse renders already in --out")
    ap.add_argument("--only", nargs="*", help="case names (default: all)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--starts", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75],
                    help="start times inside the standstill, one run each [s]")
    args = ap.parse_args(argv)
    if any(not 0.0 <= s < STANDSTILL_S - 1.0 for s in args.starts):
        ap.error(f"--starts: each within [0, {STANDSTILL_S - 1.0:g}) s (inside the standstill)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = [w for w in CASES if not args.only or w.name in args.only]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        # every case's first run renders it; the other starts reuse the render
        first, *others = args.starts
        rows = list(pool.map(run_case, cases, [out] * len(cases), [args.keep] * len(cases),
                             [first] * len(cases)))
        more = [(w, s) for s in others for w in cases]
        rows += list(pool.map(run_case, [w for w, _ in more], [out] * len(more),
                              [True] * len(more), [s for _, s in more]))
    summary = summarize(rows, [w.name for w in cases], args.starts)
    with atomic_write(out / "worlds.json") as fh:
        json.dump(jsonable(summary), fh, indent=2)
    print(table(summary["cases"]))
    print(f"worlds: {summary['passed']}/{summary['total']} cases pass in every run; worst over "
          f"{summary['runs']} runs: " + json.dumps(jsonable(summary["worst"])))
    print(f"worlds: {summary['failed_runs']} of {summary['runs']} runs fail; mean over them: "
          + json.dumps(jsonable(summary["mean"])))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "run_worlds")())
