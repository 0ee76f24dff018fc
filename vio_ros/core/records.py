"""The pipeline's output records (one per VO pose, or per zero-velocity update) and their bound."""

from __future__ import annotations

from dataclasses import dataclass

from vio_ros.core.geometry import Array


@dataclass
class FusionRecord:
    """Filter state right after a VO pose was processed (accepted or not)."""

    t_ns: int
    p_WI: Array  # (3,) [m]
    q_WI: Array  # (4,) [w, x, y, z]
    v_WI: Array  # (3,) [m/s]
    b_a: Array  # (3,) [m/s^2]
    b_g: Array  # (3,) [rad/s]
    sigma: Array  # (N_ERR,) std devs of the error state (state.py)
    scale: float  # lambda [VO units / m]
    scale_sigma: float  # std of lambda
    nis: float
    accepted: bool
    replayed: bool  # produced while replaying the initialisation window (not causal output)
    # with the unit-wander model (filter.scale_wander_sigma > 0): the mean unit exp(m) that
    # lambda wanders about, and its std [VO units / m]; else None
    mean_scale: float | None = None
    mean_scale_sigma: float | None = None


def bound_records(records: list[FusionRecord], keep: int | None) -> None:
    """Drop the oldest records beyond ``keep`` (None: keep all; in halves: amortised O(1))."""
    if keep is not None and len(records) > 2 * keep:
        del records[:-keep]
