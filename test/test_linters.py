"""The ament linters as tests (as in a ROS 2 ament_python package's test/ folder)."""

from __future__ import annotations

from pathlib import Path

from ament_flake8.main import main_with_errors
from ament_pep257.main import main as pep257_main

REPO = Path(__file__).resolve().parents[1]
PATHS = [str(REPO / p) for p in ("vio_ros", "test", "bench", "setup.py")]


def test_flake8() -> None:
    rc, errors = main_with_errors(argv=["--config", str(REPO / "setup.cfg"), *PATHS])
    assert rc == 0, f"Found {len(errors)} code style errors / warnings:\n" + "\n".join(errors)


def test_pep257() -> None:
    rc = pep257_main(argv=[*PATHS])
    assert rc == 0, "Found docstring style errors"
