"""
The benches' own bookkeeping, and their entry points' errors.

A case passes only if every run of it does, the worst over runs is reported; a bench without
its data says so in one line, with no traceback.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from bench.run_worlds import summarize


def _row(name: str, start: float, final: float, t5: float | None, start_delay: float = 1.0,
         tracked: float = 1.0) -> dict[str, Any]:
    checks = {"start<=2s": start_delay <= 2.0, "tracked>=95%": tracked >= 0.95,
              "final_lambda<=3%": final <= 0.03}
    return {"case": {"name": name}, "start_s": start, "start_after_motion_s": start_delay,
            "tracked_after_start": tracked, "final_scale_error": final,
            "vo_ate_sim3_pct_of_path": 0.1 + final, "t_within_5pct_s": t5, "checks": checks}


def test_worlds_summary_fails_a_case_on_any_run_and_takes_the_worst_over_runs() -> None:
    rows = [_row("b", 0.5, 0.045, None, tracked=0.97),  # b's second run fails (and never t5)
            _row("a", 0.5, 0.02, 12.0, start_delay=1.6),
            _row("b", 0.0, 0.01, 4.0),
            _row("a", 0.0, 0.005, 3.0)]
    s = summarize(rows, ["a", "b"], [0.0, 0.5])
    assert [(r["case"]["name"], r["start_s"]) for r in s["cases"]] == [
        ("a", 0.0), ("a", 0.5), ("b", 0.0), ("b", 0.5)]
    assert s["passed"] == 1 and s["total"] == 2 and s["runs"] == 4
    w = s["worst"]
    assert w["final_scale_error"] == 0.045 and w["start_after_motion_s"] == 1.6
    assert w["t_within_5pct_s"] == 12.0 and w["never_within_5pct"] == 1
    assert w["tracked_after_start"] == 0.97
    # the means over every run (t5 over those that reached it) and the runs that failed
    m = s["mean"]
    assert abs(m["final_scale_error"] - 0.02) < 1e-12
    assert abs(m["vo_ate_sim3_pct_of_path"] - 0.12) < 1e-12
    assert abs(m["t_within_5pct_s"] - 19.0 / 3.0) < 1e-12
    assert s["failed_runs"] == 1
    # every run passing: the case passes
    assert summarize([r for r in rows if r["final_scale_error"] < 0.03], ["a", "b"],
                     [0.0, 0.5])["passed"] == 2


@pytest.mark.parametrize("bench", ["run_sweeps", "run_renders"])
def test_a_bench_without_its_data_says_so_in_one_line(bench: str, tmp_path: Path) -> None:
    env = dict(os.environ, VIO_DATA_DIR=str(tmp_path / "no_data"))
    r = subprocess.run([sys.executable, "-m", f"bench.{bench}", "--out", str(tmp_path / "out")],
                       env=env, capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode in (1, 2), r
    assert "Traceback" not in r.stderr, r.stderr
    assert str(tmp_path / "no_data") in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"{bench}: "), r.stderr
