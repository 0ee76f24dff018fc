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

Renders into ``--out`` (``--keep`` reuses a finished render), writes ``summary.json`` there and
prints a PASS/FAIL table. Needs the shared data in ``VIO_DATA_DIR``. About 25-30 min on 2 cores.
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


def _run(dataset: Path, config: str, out: Path) -> dict[str, Any]:
    if vio_run.main(["--dataset", str(dataset), "--config", str(REPO / "config" / config),
                     "--out", str(out), "--quiet"]) != 0:
        raise SystemExit(f"run_renders: vio_run failed for {dataset}")
    return dict(json.loads((out / "metrics.json").read_text()))


def _num(m: dict[str, Any], key: str) -> float:
    v = m.get(key)
    return float("inf") if v is None else float(v)


def main(argv: list[str] | None = None) -> int:
    """Render both sequences, run them, check the targets."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="build/renders")
    ap.add_argument("--keep", action="store_true", help="reuse renders already in --out")
    args = ap.parse_args(argv)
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
    k = _run(out / "k00", "malaga.yaml", out / "k00_run")
    v = _run(out / "v101", "euroc.yaml", out / "v101_run")
    path = _num(k, "path_length_m")
    checks = {
        "kitti00": {
            "vo_tracked>=99%": k["vo"]["tracked_fraction"] >= 0.99,
            "vo_ate<2%": _num(k, "vo_ate_sim3_m") < 0.02 * path,
            "final_scale_error<2%": _num(k, "final_scale_error") < 0.02,
            "ate<1%": _num(k, "ate_se3_m") < 0.01 * path,
        },
        "v101": {
            "scale_within_3%_after_20s": _num(v, "max_scale_error_after_s") < 0.03,
            "ate<0.15m": _num(v, "ate_se3_m") < 0.15,
        },
    }
    keys = ("final_scale_error", "max_scale_error_after_s", "final_scale_error_vs_mean_unit",
            "local_scale_error_median", "local_scale_error_max", "ate_se3_m", "vo_ate_sim3_m",
            "path_length_m", "t_within_5pct", "sigma_coverage", "sigma_coverage_after_t5",
            "nis_mean", "scale_nees_mean", "local_sigma_coverage", "local_scale_nees_mean")
    summary = {name: {"metrics": {key: m.get(key) for key in keys} | {"vo": m["vo"]},
                      "checks": checks[name]} for name, m in (("kitti00", k), ("v101", v))}
    from bench import run_worlds

    run_worlds.main(["--out", str(out / "worlds")] + (["--keep"] if args.keep else []))
    summary["worlds"] = json.loads((out / "worlds" / "worlds.json").read_text())
    with atomic_write(out / "summary.json") as fh:
        json.dump(jsonable(summary), fh, indent=2)
    for name, s in summary.items():
        if name == "worlds":
            continue
        m = s["metrics"]
        print(f"{name}: " + ", ".join(f"{key} {m[key]:.4g}" for key in keys
                                      if isinstance(m.get(key), float)))
        print(f"{name:8s} " + "  ".join(f"{c} {'PASS' if ok else 'FAIL'}"
                                        for c, ok in s["checks"].items()))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
