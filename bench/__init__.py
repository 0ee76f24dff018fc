"""Benchmark scripts (make bench, make sweeps)."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def print_figures(run: Callable[[], dict[str, float]], width: int, doc: str | None,
                  argv: list[str] | None) -> int:
    """Run a bench that takes no arguments but --help (``doc``) and print its figures."""
    argparse.ArgumentParser(description=doc,
                            formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    for k, v in run().items():
        print(f"{k:{width}s} {v:.3f}")
    return 0
