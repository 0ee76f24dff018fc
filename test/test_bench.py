"""The benches' own bookkeeping: a case passes only if every run of it does; worst over runs."""

from __future__ import annotations

from typing import Any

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
