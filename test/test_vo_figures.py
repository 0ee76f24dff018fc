"""The VO-only figures: Sim(3) ATE over maps, and the unit against a speed channel."""

from __future__ import annotations

import numpy as np
import pytest

from vio_ros.core.evaluation.vo import sim3_ate, unit_stability
from vio_ros.core.geometry import so3_exp
from vio_ros.core.io.euroc import SpeedReference
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.trajectory import Trajectory

S = 1_000_000_000
Q = np.array([1.0, 0.0, 0.0, 0.0])


def _truth(n: int = 101) -> Trajectory:
    """Return a 10 s, 10 Hz drive along a curve (the body = the camera: T_BS identity)."""
    t = np.arange(n, dtype=np.int64) * S // 10
    u = np.arange(n) / 10.0
    return Trajectory(t, np.column_stack([5.0 * u, 2.0 * np.sin(u), 0.1 * u]), np.tile(Q, (n, 1)))


def test_sim3_ate_aligns_each_map_on_its_own_and_sums_their_paths() -> None:
    gt = _truth()
    rng = np.random.default_rng(3)
    maps, sq, length = [], [], 0.0
    for k, (scale, lo, hi) in enumerate(((0.5, 0, 40), (3.0, 50, 101))):
        R = so3_exp(np.array([0.1 * k, 0.7, -0.2]))
        noise = rng.normal(0.0, 0.02, (hi - lo, 3))
        noise -= noise.mean(axis=0)
        p = scale * (gt.p[lo:hi] + noise) @ R.T + [3.0, -1.0, 2.0]
        maps.append(Trajectory(gt.t_ns[lo:hi], p, np.tile(Q, (hi - lo, 1))))
        sq.append(np.sum(noise**2, axis=1))
        length += float(np.sum(np.linalg.norm(np.diff(gt.p[lo:hi], axis=0), axis=1)))
    out = sim3_ate(maps, gt, CameraConfig())
    # each map's own similarity takes its unit, rotation and offset away; the noise is left
    # (to first order: the alignment also fits a little of it)
    assert out["vo_ate_sim3_m"] == pytest.approx(float(np.sqrt(np.mean(np.concatenate(sq)))),
                                                 rel=0.1)
    assert out["vo_path_length_m"] == pytest.approx(length)
    assert out["vo_ate_sim3_pct_of_path"] == pytest.approx(100 * out["vo_ate_sim3_m"] / length)
    one = sim3_ate(maps[:1] + [Trajectory(gt.t_ns[:2], gt.p[:2], np.tile(Q, (2, 1)))], gt,
                   CameraConfig())  # a map of 2 poses is left out
    assert one["vo_path_length_m"] == pytest.approx(
        float(np.sum(np.linalg.norm(np.diff(gt.p[0:40], axis=0), axis=1))))


def test_unit_stability_is_per_map_in_whole_windows() -> None:
    """Two maps at units 2 and 5 against a 10 m/s channel: no deviation, 2 s windows only."""
    t = np.arange(0, 101, dtype=np.int64) * S // 10  # 10 s at 10 Hz
    speed = SpeedReference(t.copy(), np.full(len(t), 10.0))
    x = 10.0 * t / S  # metres driven
    maps = [Trajectory(t[:51], np.column_stack([2.0 * x[:51], 0 * x[:51], 0 * x[:51]]),
                       np.tile(Q, (51, 1))),
            Trajectory(t[50:], np.column_stack([5.0 * x[50:], 0 * x[50:], 0 * x[50:]]),
                       np.tile(Q, (51, 1)))]
    out = unit_stability(maps, speed, window_s=2.0)
    assert out["unit_windows"] == 4  # 5 s each: two whole 2 s windows per map
    np.testing.assert_allclose(out["units"], [2.0, 2.0, 5.0, 5.0])
    assert out["unit_max_deviation"] == pytest.approx(0.0, abs=1e-12)
    assert out["unit_mean"] == pytest.approx(3.5)
    # a unit that rises by 10 % in the second window of one map
    p = np.column_stack([2.0 * x[:51], 0 * x[:51], 0 * x[:51]])
    p[21:, 0] = p[20, 0] + 2.2 * (x[21:51] - x[20])
    out = unit_stability([Trajectory(t[:51], p, np.tile(Q, (51, 1)))], speed, window_s=2.0)
    np.testing.assert_allclose(out["units"], [2.0, 2.2])
    assert out["unit_max_deviation"] == pytest.approx(0.2 / 4.2)


def test_local_units_and_lambdas_coverage_of_them() -> None:
    """A VO whose unit steps from 2 to 3 at 10 s; lambda held at 2 +- 0.1 covers the first half."""
    from vio_ros.core.evaluation.fusion import _local_coverage, local_units
    from vio_ros.core.records import FusionRecord

    t = np.arange(0, 201, dtype=np.int64) * S // 10  # 20 s at 10 Hz
    u = t / S
    gt_c = np.column_stack([5.0 * u, np.sin(u), 0.0 * u])
    unit = np.where(u <= 10.0, 2.0, 3.0)
    steps = np.diff(gt_c, axis=0) * unit[1:, None]
    vo_c = np.vstack([2.0 * gt_c[:1], 2.0 * gt_c[:1] + np.cumsum(steps, axis=0)])
    w = 2 * S
    centres, units = local_units(t, vo_c, gt_c, w)
    np.testing.assert_array_equal(centres, np.arange(2, 19) * S)  # every 1 s, w from the ends
    clear = np.abs(centres - 10 * S) >= w  # the window does not cross 10 s
    np.testing.assert_allclose(units[clear], np.where(centres[clear] < 10 * S, 2.0, 3.0),
                               rtol=1e-9)
    assert np.all((units[~clear] > 2.0) & (units[~clear] < 3.0))
    # the GT -> VO similarity's scale (as true_scale): with noise on the VO it differs from the
    # inverse of the VO -> GT one
    from vio_ros.core.evaluation.alignment import umeyama

    noisy = vo_c + np.random.default_rng(5).normal(0.0, 0.5, vo_c.shape)
    _, u_noisy = local_units(t, noisy, gt_c, w)
    sel = np.abs(t - 5 * S) <= w
    assert u_noisy[3] == pytest.approx(umeyama(gt_c[sel], noisy[sel]).scale, rel=1e-12)
    assert abs(u_noisy[3] * umeyama(noisy[sel], gt_c[sel]).scale - 1.0) > 1e-3
    recs = [FusionRecord(int(tk), np.zeros(3), Q, np.zeros(3), np.zeros(3), np.zeros(3),
                         np.zeros(28), 2.0, 0.1, 1.0, True, False) for tk in t]
    out = _local_coverage(recs, t, vo_c, gt_c, w)
    inside = np.abs(units - 2.0) <= 0.3
    assert out["local_samples"] == len(units) == 17
    assert out["local_sigma_coverage"] == pytest.approx(float(np.mean(inside)))
    assert out["local_scale_nees_mean"] == pytest.approx(float(np.mean(((2.0 - units) / 0.1) ** 2)))
