"""The tools' argument types: a number no flag can mean is one line naming the flag."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from vio_ros.tools.args import finite_float, seed_int


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "1e300", "1.000001e9", "abc", ""])
def test_finite_float_refuses_what_no_flag_means(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        finite_float(text)


def test_finite_float_takes_finite_numbers_up_to_the_bound() -> None:
    assert finite_float("1e9") == 1e9 and finite_float("-1e9") == -1e9
    assert finite_float("0.25") == 0.25 and finite_float("-3") == -3.0


def test_seed_int() -> None:
    assert seed_int("0") == 0 and seed_int("12345678901234567890") == 12345678901234567890
    for bad in ("-1", "1.5", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_int(bad)


@pytest.mark.parametrize(("module", "argv", "says"), [
    # each was a traceback: int(nan), int(inf * 1e9), numpy's refusal of a negative seed
    ("vio_ros.tools.vio_run", ["--dataset", "X", "--out", "O", "--start", "nan"],
     "argument --start: 'nan' is not a finite number"),
    ("vio_ros.tools.vio_run", ["--dataset", "X", "--out", "O", "--duration", "inf"],
     "argument --duration: 'inf' is not a finite number"),
    ("vio_ros.tools.vio_run", ["--dataset", "X", "--out", "O", "--start", "1e300"],
     "argument --start: '1e300' is not a finite number within +-1e+09"),
    ("vio_ros.tools.vio_demo", ["--out", "O", "--seed", "-3"],
     "argument --seed: -3 is not a seed"),
    ("vio_ros.tools.vio_simulate", ["--out", "O", "--speed", "nan"],
     "argument --speed: 'nan' is not a finite number"),
    ("vio_ros.ros.replay", ["B", "--start", "nan"], "argument --start: 'nan' is not a finite"),
    ("vio_ros.ros.replay", ["B", "--rate", "inf"], "argument --rate: 'inf' is not a finite"),
    ("vio_ros.ros.replay", ["B", "--start", "-5"], "--start: -5.0 s: seconds into the bag, >= 0"),
])
def test_a_flag_no_number_can_mean_is_one_line(tmp_path: object, module: str, argv: list[str],
                                               says: str) -> None:
    res = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, \
        res.stderr


def test_initial_scale_takes_auto_or_a_vo_unit() -> None:
    from vio_ros.tools.args import initial_scale

    assert initial_scale("auto") == 0.0 and initial_scale("2.5") == 2.5
    for bad in ("1e7", "0", "-1", "nan", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            initial_scale(bad)
