"""Telling a VO frame jump from a faulty VO (jumps.jump_is_coherent)."""

from __future__ import annotations

import numpy as np
import pytest

from vio_ros.core.geometry import so3_exp
from vio_ros.core.jumps import jump_is_coherent
from vio_ros.core.options import FilterOptions

OPTIONS = FilterOptions()
SIGMA = 0.02  # the positions' measurement std [VO units]


def _predictions(n: int = 5) -> np.ndarray:
    """Return a car's predicted VO positions (n, 3): 1 VO unit a pose, a gentle curve."""
    k = np.arange(n, dtype=np.float64)
    return np.column_stack([k, 0.05 * k**2, 0.01 * k])


def _noisy(z: np.ndarray, seed: int = 0) -> np.ndarray:
    return z + np.random.default_rng(seed).normal(0.0, SIGMA, z.shape)


def test_a_jump_with_an_offset_a_rotation_or_another_unit_is_coherent() -> None:
    h = _predictions()
    R = so3_exp(np.array([0.02, -0.01, 0.3]))
    assert jump_is_coherent(_noisy(h + [20.0, -3.0, 1.0]), h, SIGMA, OPTIONS)
    assert jump_is_coherent(_noisy(h @ R.T + [5.0, 0.0, 0.0]), h, SIGMA, OPTIONS)
    # lambda 0.6 x the truth: the VO moves 1 / 0.6 as far as predicted (a wrong lambda)
    assert jump_is_coherent(_noisy(h / 0.6 + [1.0, 2.0, 0.0]), h, SIGMA, OPTIONS)


@pytest.mark.parametrize("junk", ["frozen", "zeros", "garbage", "huge", "nan", "too_far"])
def test_a_faulty_vo_is_not_coherent(junk: str) -> None:
    h = _predictions() + [100.0, 40.0, 0.0]
    z = {"frozen": np.tile(h[0] + [3.0, 0.0, 0.0], (5, 1)),
         "zeros": np.zeros((5, 3)),
         "garbage": np.random.default_rng(1).normal(0.0, 50.0, (5, 3)),
         "huge": np.full((5, 3), 1e300) * np.array([1.0, -1.0, 1.0]) * np.arange(1, 6)[:, None],
         "nan": np.where(np.arange(5)[:, None] == 2, np.nan, h),
         "too_far": h * 8.0}[junk]  # beyond jump_max_ratio
    assert not jump_is_coherent(z, h, SIGMA, OPTIONS)


def test_a_vo_slightly_off_its_track_is_coherent_a_wandering_one_not() -> None:
    h = _predictions()
    bend = np.zeros_like(h)
    bend[:, 1] = np.array([0.0, 1.0, 0.0, -1.0, 0.0])  # zig-zag across the direction of travel
    spread = np.sqrt(np.mean(np.sum((h - h.mean(axis=0)) ** 2, axis=1)))
    small = 0.5 * OPTIONS.jump_max_residual * spread
    assert jump_is_coherent(h + small * bend + 7.0, h, SIGMA, OPTIONS)
    assert not jump_is_coherent(h + 4.0 * OPTIONS.jump_max_residual * spread * bend, h,
                                SIGMA, OPTIONS)


def test_at_a_standstill_an_offset_is_a_jump_and_a_moving_vo_is_not() -> None:
    h = np.tile([4.0, 1.0, 0.0], (5, 1)) + np.random.default_rng(2).normal(0.0, 0.001, (5, 3))
    assert jump_is_coherent(h + [9.0, 0.0, 0.0], h, SIGMA, OPTIONS)
    assert not jump_is_coherent(_predictions(), h, SIGMA, OPTIONS)


def test_fewer_than_three_poses_keep_the_reanchor() -> None:
    h = _predictions(2)
    assert jump_is_coherent(np.zeros((2, 3)), h, SIGMA, OPTIONS)
