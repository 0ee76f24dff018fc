"""The lambda0 re-check's decisions: when an alignment is confident, and when it restarts."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from scipy.stats import chi2

from vio_ros.core import state as st
from vio_ros.core.eskf import ImuSample
from vio_ros.core.initialization import AlignmentResult
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import PipelineOptions
from vio_ros.core.scale_check import Aligner, ScaleRecheck

Q = np.array([1.0, 0.0, 0.0, 0.0])


def _alignment(scale: float, rel_sigma: float, residual_m: float = 0.01) -> AlignmentResult:
    return AlignmentResult(scale, rel_sigma * scale, np.zeros(3), np.array([0.0, 0.0, -9.81]),
                           np.zeros(3), residual_m, 10)


def _pose(t_s: float, x: float = 0.0) -> PoseMeasurement:
    return PoseMeasurement(int(t_s * 1e9), np.array([x, 0.0, 0.0]), Q)


class _StubAligner(Aligner):
    """Answers every alignment with ``result``, counting the calls."""

    def __init__(self, result: AlignmentResult | None) -> None:
        super().__init__(PipelineOptions(), Q, np.zeros(3), lambda: np.zeros(3))
        self.result, self.calls = result, 0

    def align(self, *args: Any, **kwargs: Any) -> AlignmentResult | None:
        self.calls += 1
        return self.result


def _filter(scale: float, sigma_s: float) -> Any:
    """Stand in for the running filter as the re-check reads it: s = ln(lambda), its std."""
    sig = np.zeros(st.S + 1)
    sig[st.S] = sigma_s
    return SimpleNamespace(x=SimpleNamespace(s=math.log(scale), scale=scale), sigma=lambda: sig)


def test_an_alignment_is_confident_when_precise_fitting_and_moved() -> None:
    aligner = Aligner(PipelineOptions(), Q, np.zeros(3), lambda: np.zeros(3))
    moved = [_pose(0.0), _pose(2.0, 1.0)]  # 1 VO unit at lambda 2: 0.5 m (0.2 m needed)
    assert aligner.confident(_alignment(2.0, 0.05), moved)
    assert not aligner.confident(_alignment(2.0, 0.12), moved)  # std above 10 %
    assert not aligner.confident(_alignment(2.0, 0.05, residual_m=0.06), moved)  # 5 cm RMS
    assert not aligner.confident(_alignment(2.0, 0.05), [_pose(0.0), _pose(2.0, 0.3)])  # 0.15 m


def _automatic(result: AlignmentResult, start_rel_sigma: float = 0.2) -> tuple[ScaleRecheck,
                                                                               _StubAligner]:
    aligner = _StubAligner(result)
    check = ScaleRecheck(aligner)
    imu = [ImuSample(k * 5_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81])) for k in range(10)]
    check.start(imu, [_pose(0.0), _pose(1.0, 1.0)], None, start_rel_sigma)
    return check, aligner


@pytest.mark.parametrize(("ds", "restart"), [(0.12, False), (0.16, True)])
def test_the_automatic_recheck_tests_both_variances(ds: float, restart: bool) -> None:
    """d^2 > chi2_1(0.95) (sigma_a^2 + sigma_f^2): at 0.05 each the limit is |d| = 0.139."""
    assert math.sqrt(chi2.ppf(0.95, 1) * 2 * 0.05**2) == pytest.approx(0.1386, abs=1e-4)
    check, _ = _automatic(_alignment(2.0, 0.05))
    decision = check.observe(_pose(3.0, 3.0), _filter(2.0 * math.exp(ds), 0.05))
    assert (decision is not None) is restart
    assert check.scale_check is not None and check.scale_check.restarted is restart
    assert not check.active  # once


def test_the_automatic_recheck_waits_for_a_more_precise_alignment_every_quarter_second() -> None:
    """auto_check_gain 2: a confident relative std of 0.09 against the start's 0.15 waits."""
    check, aligner = _automatic(_alignment(2.0, 0.09), start_rel_sigma=0.15)
    f = _filter(2.0 * math.exp(0.5), 0.05)  # far off: would restart if tested
    assert check.observe(_pose(3.0, 3.0), f) is None
    assert check.observe(_pose(3.1, 3.1), f) is None  # 0.1 s later: not aligned again
    assert aligner.calls == 1 and check.scale_check is None and check.active
    assert check.observe(_pose(3.3, 3.3), f) is None
    assert aligner.calls == 2
    aligner.result = _alignment(2.0, 0.07)  # twice as precise as the start's: tested
    assert check.observe(_pose(3.6, 3.6), f) is not None


@pytest.mark.parametrize(("ds", "restart"), [(0.02, False), (0.03, True)])
def test_a_configured_lambda0_restarts_outside_half_a_sigma_then_is_checked_again(
        ds: float, restart: bool) -> None:
    """scale_check_sigmas 0.5 of a 5 % alignment: 2.5 %; a restart hands over to the auto check."""
    aligner = _StubAligner(_alignment(2.0, 0.05))
    check = ScaleRecheck(aligner)
    imu = [ImuSample(k * 5_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81])) for k in range(10)]
    check.start(imu, [_pose(0.0), _pose(1.0, 1.0)], None, None)
    f = _filter(2.0 * math.exp(ds), 0.01)
    assert check.observe(_pose(2.5, 2.5), f) is None  # 1.5 s after settling: too short
    assert aligner.calls == 0
    decision = check.observe(_pose(3.5, 3.5), f)
    assert aligner.calls == 1 and (decision is not None) is restart
    assert check.scale_check is not None and check.scale_check.restarted is restart
    assert check.active is restart  # restarted: the automatic re-check follows
