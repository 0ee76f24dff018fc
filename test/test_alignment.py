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
