"""Argument types shared by the command-line tools (no heavy imports: vio_replay uses them)."""

from __future__ import annotations

import argparse
import math

MAX_ARGUMENT_MAGNITUDE = 1e9  # no tool's number means anything beyond this in its unit


def finite_float(text: str) -> float:
    """
    Parse a finite number within +-``MAX_ARGUMENT_MAGNITUDE`` (an argparse type).

    nan, inf and numbers beyond are typos or unit mistakes; argparse reports them in one line
    naming the flag (exit 2). A nan --start or an inf --duration was a traceback in int().
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and abs(value) <= MAX_ARGUMENT_MAGNITUDE):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a finite number within +-{MAX_ARGUMENT_MAGNITUDE:g}")
    return value


def seed_int(text: str) -> int:
    """Parse a random seed, an integer >= 0 (an argparse type; numpy refuses a negative one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is not a seed (an integer >= 0)")
    return value


def initial_scale(text: str) -> float:
    """
    Parse ``--initial-scale``: 'auto' (0.0, the VO-IMU alignment) or lambda0 [VO units/m].

    A lambda0 no VO has (:func:`vio_ros.core.options.scale_problem`) is refused (an argparse
    type: one line naming the flag).
    """
    from vio_ros.core.options import scale_problem

    if text == "auto":
        return 0.0
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number or 'auto'") from None
    problem = scale_problem(value)
    if problem is not None:
        raise argparse.ArgumentTypeError(problem)
    return value
