"""
make renders: the VO issue's acceptance runs on rendered sequences along real trajectories.

- ``kitti00``: a car along the KITTI 00 ground truth (285 s, 2.08 km, Málaga camera 800x600 at
  20 Hz, IMU synthesised at 100 Hz with Xsens-class noise), ``vio_run --config
  config/malaga.yaml`` with the automatic lambda0. Targets: VO tracked >= 99 %, VO ATE (Sim(3))
  < 2 % of the path, final_scale_error < 2 %, fused ATE (SE(3)) < 1 % of the path.
- ``v101``: EuRoC V1_01 rendered along its true trajectory with its real IMU and cam0,
  ``vio_run --config config/euroc.yaml``. Targets: lambda within 3 % from 20 s after the filter
  starts (``max_scale_error_after_s``), fused ATE < 0.15 m.

- ``worlds``: the worlds matrix of bench/run_worlds.py (8 streets the VO was not tuned on: widths,
  speeds, rates, textures, cameras, exposure), one table row per case.

Each of ``kitti00`` and ``v101`` runs from two starts (``--starts``, default 0 and 0.5 s): the
same render, but every frame and decision shifts, which is enough to move single results; the
targets must hold in every run, and ``summary.json`` gives each run and the worst over them.

Renders into ``--out`` (``--keep`` reuses a finished render), writes ``summary.json`` there and
prints a PASS/FAIL table. Needs the shared data in ``VIO_DATA_DIR``. About 30-35 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from vio_ros.core.io.formats import atomic_write
from vio_ros.tools import vio_run, vio_simulate
from vio_ros.tools.common import jsonable
from vio_ros.tools.datasets import REPO, data_dir


def _render(args: list[str], out: Path, keep: bool) -> None:
    if keep and (out / "mav0" / "cam0" / "data.csv").exists():
        return
    if vio_simulate.main([*args, "--out", str(out)]) != 0:
        raise SystemExit(f"run_renders: vio_simulate failed for {out}")


def _run(dataset: Path, config: str, out: Path, start_s: float) -> dict[str, Any]:
    if vio_run.main(["--dataset", str(dataset), "--config", str(REPO / "config" / config),
                     "--out", str(out), "--quiet", "--start", str(start_s)]) != 0:
        raise SystemExit(f"run_renders: vio_run failed for {dataset}")
    return dict(json.loads((out / "metrics.json").read_text()))


def _num(m: dict[str, Any], key: str) -> float:
    v = m.get(key)
    return float("inf") if v is None else float(v)


def _checks(name: str, m: dict[str, Any]) -> dict[str, bool]:
    """Return the targets of one run of ``kitti00`` or ``v101``: name -> met."""
    if name == "kitti00":
        path = _num(m, "path_length_m")
        return {"vo_tracked>=99%": m["vo"]["tracked_fraction"] >= 0.99,
                "vo_ate<2%": _num(m, "vo_ate_sim3_m") < 0.02 * path,
                "final_scale_error<2%": _num(m, "final_scale_error") < 0.02,
                "ate<1%": _num(m, "ate_se3_m") < 0.01 * path}
    return {"scale_within_3%_after_20s": _num(m, "max_scale_error_after_s") < 0.03,
            "ate<0.15m": _num(m, "ate_se3_m") < 0.15}


KEYS = ("final_scale_error", "max_scale_error_after_s", "final_scale_error_vs_mean_unit",
        "local_scale_error_median", "local_scale_error_max", "ate_se3_m", "vo_ate_sim3_m",
        "path_length_m", "t_within_5pct", "sigma_coverage", "sigma_coverage_after_t5",
        "nis_mean", "scale_nees_mean", "local_sigma_coverage", "local_scale_nees_mean")
# the worst over the runs: the largest of these, the smallest of the coverages
LOWER_IS_WORSE = ("sigma_coverage", "sigma_coverage_after_t5", "local_sigma_coverage")


def main(argv: list[str] | None = None) -> int:
    """Render both sequences, run them from every start, check the targets."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="build/renders")
    ap.add_argument("--keep", action="store_true", help="reuse renders already in --out")
    ap.add_argument("--starts", type=float, nargs="+", default=[0.0, 0.5],
                    help="start times, one run each [s]")
    args = ap.parse_args(argv)
    if any(not 0.0 <= s < 2.0 for s in args.starts):
        ap.error("--starts: each within [0, 2) s")
    out = Path(args.out)
    d = data_dir()
    kitti, euroc = d / "kitti00", d / "euroc_v101"
    _render(["--trajectory", str(kitti / "poses_gt.txt"), "--times", str(kitti / "times.txt"),
             "--duration", "285", "--imu-rate", "100", "--imu-config",
             str(REPO / "config" / "xsens_mti.yaml"), "--noise", "1.5"], out / "k00", args.keep)
    _render(["--trajectory", str(euroc / "groundtruth.tum"), "--format", "tum", "--imu",
             str(euroc / "imu0" / "data.csv"), "--imu-config", str(euroc / "imu0" / "sensor.yaml"),
             "--camera-config", str(euroc / "cam0" / "sensor.yaml"), "--world", "room",
             "--duration", "150", "--noise", "1.0"], out / "v101", args.keep)
    summary: dict[str, Any] = {}
    for name, data, config in (("kitti00", "k00", "malaga.yaml"), ("v101", "v101", "euroc.yaml")):
        runs = []
        for start in args.starts:
            run_out = out / (f"{data}_run" if start == 0.0 else f"{data}_run_{start:g}s")
            m = _run(out / data, config, run_out, start)
            runs.append({"start_s": start, "metrics": {key: m.get(key) for key in KEYS}
                         | {"vo": m["vo"]}, "checks": _checks(name, m)})
        worst = {}
        for key in KEYS:
            vals = [float(r["metrics"][key]) for r in runs if r["metrics"][key] is not None]
            if vals:
                worst[key] = min(vals) if key in LOWER_IS_WORSE else max(vals)
        summary[name] = {"runs": runs, "worst": worst,
                         "checks": {c: all(r["checks"][c] for r in runs)
                                    for c in runs[0]["checks"]}}
    from bench import run_worlds

    run_worlds.main(["--out", str(out / "worlds")] + (["--keep"] if args.keep else []))
    summary["worlds"] = json.loads((out / "worlds" / "worlds.json").read_text())
    with atomic_write(out / "summary.json") as fh:
        json.dump(jsonable(summary), fh, indent=2)
    for name, s in summary.items():
        if name == "worlds":
            continue
        for r in s["runs"]:
            m = r["metrics"]
            print(f"{name} from {r['start_s']:g} s: " + ", ".join(
                f"{key} {m[key]:.4g}" for key in KEYS if isinstance(m.get(key), float)))
        print(f"{name} worst of {len(s['runs'])} runs: " + ", ".join(
            f"{key} {v:.4g}" for key, v in s["worst"].items()))
        print(f"{name:8s} " + "  ".join(f"{c} {'PASS' if ok else 'FAIL'}"
                                        for c, ok in s["checks"].items()))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "run_renders")())
