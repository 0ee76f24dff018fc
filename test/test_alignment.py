"""Umeyama Sim(3) / SE(3) / position+yaw alignment and the ATE built on it."""

from __future__ import annotations

import numpy as np
import pytest

from vio_ros.core.evaluation.alignment import ate_rms, umeyama
from vio_ros.core.geometry import so3_exp


def test_sim3_se3_and_yaw_recover_a_known_transform() -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(size=(50, 3)) * [10.0, 5.0, 2.0]
    R, t, s = so3_exp(np.array([0.3, -0.5, 1.2])), np.array([4.0, -2.0, 7.0]), 2.5
    y = s * x @ R.T + t
    a = umeyama(x, y)
    np.testing.assert_allclose(a.R, R, atol=1e-12)
    np.testing.assert_allclose(a.t, t, atol=1e-10)
    assert a.scale == pytest.approx(s, rel=1e-12)
    assert ate_rms(x, y, a) == pytest.approx(0.0, abs=1e-10)
    # SE(3): the same rotation for a rigid motion, scale held at 1
    rigid = umeyama(x, x @ R.T + t, with_scale=False)
    np.testing.assert_allclose(rigid.R, R, atol=1e-12)
    assert rigid.scale == 1.0
    # the Sim(3) scale is what a scaled copy needs; SE(3) leaves an error there
    assert ate_rms(x, y, umeyama(x, y, with_scale=False)) > 1.0
    # position + yaw: a yaw and a shift come back; the scale stays 1
    Rz = so3_exp(np.array([0.0, 0.0, -2.0]))
    yaw = umeyama(x, x @ Rz.T + t, yaw_only=True)
    np.testing.assert_allclose(yaw.R, Rz, atol=1e-12)
    np.testing.assert_allclose(yaw.t, t, atol=1e-10)
    assert yaw.scale == 1.0


def test_a_mirrored_point_set_still_gets_a_rotation() -> None:
    """Mirrored points get the best proper rotation (det +1), not the reflection."""
    rng = np.random.default_rng(8)
    x = rng.normal(size=(30, 3)) * [5.0, 3.0, 1.0]
    y = x * [1.0, 1.0, -1.0]
    a = umeyama(x, y)
    assert np.linalg.det(a.R) == pytest.approx(1.0)
    np.testing.assert_allclose(a.R @ a.R.T, np.eye(3), atol=1e-12)
    # it keeps the two large axes and flips the thin one's sign through a rotation about x or y
    assert ate_rms(x, y, a) < ate_rms(x, y, umeyama(x, x))
    # and the scale is the best one for that rotation (least squares with R fixed)
    xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
    best = float(np.sum(yc * (xc @ a.R.T)) / np.sum(xc * xc))
    assert a.scale == pytest.approx(best, rel=1e-9) and a.scale < 1.0


def test_alignment_needs_three_matching_points() -> None:
    with pytest.raises(ValueError, match="N >= 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="N >= 3"):
        umeyama(np.zeros((4, 3)), np.zeros((5, 3)))


def _drifting_vo(n: int = 400, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Return truth positions (n, 3) [m] of a curving drive and a VO of them (unit 2.5, drift)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 40.0, n)
    gt = np.column_stack([100.0 * np.sin(t / 15.0), 60.0 * (1.0 - np.cos(t / 15.0)), 0.2 * t])
    drift = np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0)  # a random walk [m]
    R = so3_exp(np.array([0.1, -0.2, 0.7]))
    return gt, 2.5 * (gt + drift) @ R.T + [3.0, 1.0, -2.0]


@pytest.mark.parametrize("junk", ["frozen", "zeros", "far", "huge", "quarter_frozen"])
def test_consistent_pairs_drop_a_vo_s_junk_and_only_that(junk: str) -> None:
    from vio_ros.core.evaluation.alignment import consistent_pairs

    gt, vo = _drifting_vo()
    assert np.all(consistent_pairs(gt, vo))  # a drifting VO loses nothing
    clean = umeyama(gt, vo).scale
    k = 100 if junk == "quarter_frozen" else 20
    bad = vo.copy()
    bad[200:200 + k] = {"frozen": vo[199], "zeros": 0.0, "far": 1e3, "huge": 1e300,
                        "quarter_frozen": vo[199]}[junk]
    keep = consistent_pairs(gt, bad)
    assert np.all(keep[:200]) and np.all(keep[200 + k:])
    # a frozen VO's first poses are within its own error of the truth (1.7 units a pose, the
    # drift's residuals ~1 unit): those may stay
    assert int(np.count_nonzero(keep[200:200 + k])) <= (10 if "frozen" in junk else 0)
    assert umeyama(gt[keep], bad[keep]).scale == pytest.approx(clean, rel=1e-3)
    if junk in ("zeros", "far", "quarter_frozen"):  # without the cleaning: far off
        assert abs(umeyama(gt, bad).scale / clean - 1.0) > 0.01


def test_consistent_pairs_take_few_points_and_non_finite_ones() -> None:
    from vio_ros.core.evaluation.alignment import consistent_pairs

    gt, vo = _drifting_vo(20)
    assert consistent_pairs(gt[:2], vo[:2]).tolist() == [True, True]
    vo[5] = np.nan
    keep = consistent_pairs(gt, vo)
    assert not keep[5] and int(keep.sum()) == 19
