"""
Figures of a VO run on its own (no IMU): accuracy against truth, unit stability against a speed.

The VO's positions are camera centres in VO units; the truth's are camera centres in metres
(``common_camera_positions`` applies ``T_BS``). A Sim(3) (Umeyama) alignment per map removes the
VO's unknown frame and unit; what is left is its shape error.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import nnls

from vio_ros.core.evaluation.alignment import umeyama
from vio_ros.core.evaluation.fusion import common_camera_positions, local_units
from vio_ros.core.geometry import Array, quats_to_rots, so3_log_batch
from vio_ros.core.io.euroc import SpeedReference
from vio_ros.core.io.formats import CameraConfig
from vio_ros.core.trajectory import Trajectory


def path_length(p: np.ndarray) -> float:
    """Sum of the step lengths of a (N, 3) polyline [its units]."""
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def sim3_ate(maps: list[Trajectory], gt: Trajectory, camera: CameraConfig) -> dict[str, Any]:
    """
    RMS position error [m] over every VO map, each aligned to the truth by its own Sim(3).

    Returns ``vo_ate_sim3_m``, the truth's path length over the aligned poses
    ``vo_path_length_m`` and ``vo_ate_sim3_pct_of_path``; None values when no map has 3 poses
    inside the truth.
    """
    sq: list[float] = []
    length = 0.0
    for traj in maps:
        if int(np.sum((traj.t_ns >= gt.t_ns[0]) & (traj.t_ns <= gt.t_ns[-1]))) < 3:
            continue
        vo_c, gt_c = common_camera_positions(traj, gt, camera)
        al = umeyama(vo_c, gt_c, with_scale=True)
        sq.extend(np.sum((al.apply(vo_c) - gt_c) ** 2, axis=1).tolist())
        length += path_length(gt_c)
    if not sq:
        return {"vo_ate_sim3_m": None, "vo_path_length_m": None, "vo_ate_sim3_pct_of_path": None}
    ate = float(np.sqrt(np.mean(sq)))
    return {"vo_ate_sim3_m": ate, "vo_path_length_m": length,
            "vo_ate_sim3_pct_of_path": 100.0 * ate / length if length > 0 else None}


def unit_stability(maps: list[Trajectory], speed: SpeedReference,
                   window_s: float = 2.0) -> dict[str, Any]:
    """
    Compare the VO's unit with a speed channel: VO distance / speed distance in windows.

    Each map is cut into consecutive windows of ``window_s`` [s] (a last, shorter part is left
    out); the unit of a window is its VO path length over the distance the speed integrates to
    [VO units per metre]. Returns the mean unit, the largest relative deviation of a window from
    the mean (``unit_max_deviation``), the number of windows and the per-window units; a map's
    own mean is used when there are several maps (each has its own unit).
    """
    units: list[float] = []
    devs: list[float] = []
    w_ns = int(window_s * 1e9)
    for traj in maps:
        mine: list[float] = []
        k = 0
        while k < len(traj) - 1:
            end = int(np.searchsorted(traj.t_ns, traj.t_ns[k] + w_ns))
            if end >= len(traj):
                break
            d_m = speed.distance(int(traj.t_ns[k]), int(traj.t_ns[end]))
            if d_m > 0:
                mine.append(path_length(traj.p[k:end + 1]) / d_m)
            k = end
        if mine:
            mean = float(np.mean(mine))
            devs.extend(abs(u / mean - 1.0) for u in mine)
            units.extend(mine)
    if not units:
        return {"unit_mean": None, "unit_max_deviation": None, "unit_windows": 0,
                "unit_window_s": window_s, "units": []}
    return {"unit_mean": float(np.mean(units)), "unit_max_deviation": float(np.max(devs)),
            "unit_windows": len(units), "unit_window_s": window_s, "units": units}


def drift_rates(vo: Trajectory, gt: Trajectory, camera: CameraConfig, tilt_lag_s: float = 10.0,
                unit_lag_s: float = 20.0, window_s: float = 10.0) -> dict[str, Any]:
    """
    How fast a VO's frame tilts and its unit drifts, as random-walk rates against the truth.

    ``vo``: camera poses of one VO map (VO frame and units); ``gt``: the body truth. The VO's
    frame is put onto the truth's by the Sim(3) of the camera positions (whole map), so a
    constant offset does not count; what is left drifts.

    - ``vo_tilt_random_walk`` [rad/sqrt(s)]: per horizontal axis, from the mean square
      increments D(L) = E|e(t + L) - e(t)|^2 at L = ``tilt_lag_s`` and at 1 s:
      sqrt((D(L) - D(1 s)) / (2 (L - 1 s))), which white pose noise does not enter. e (N, 3)
      = down x R_WC R_VC^T R_VW down is each pose's small-angle tilt error in the world frame
      (the VO's down seen through the true camera orientation; R_VW from the Sim(3)). The
      filter's ``vision_rollpitch_random_walk`` is the same quantity (the VO frame's roll and
      pitch against gravity). ``vo_tilt_max_deg``: the largest tilt error.
    - ``vo_unit_random_walk`` [1/sqrt(s)]: sqrt(E[d ln u]^2 / L) over L = ``unit_lag_s``, u the
      VO's local unit (the Sim(3) scale over +-``window_s`` every 1 s; on a short run a
      quarter of its span, and the lag at most half the span of the local units, as
      ``unit_lag_s`` reports); the filter's ``scale_random_walk``. A window's unit is taken as
      the random walk's mean over the window, so the variance is divided by the lag that two
      such means see (:func:`_box_lag`), not by L. A unit that drifts back (a road-held one)
      shows a rate that falls with the lag.

    None where the span is too short: under twice ``tilt_lag_s`` for the tilt, a lag under 2 s
    for the unit.
    """
    out: dict[str, Any] = {"vo_tilt_random_walk": None, "vo_tilt_max_deg": None,
                           "vo_unit_random_walk": None, "tilt_lag_s": tilt_lag_s,
                           "unit_lag_s": unit_lag_s}
    mask = (vo.t_ns >= gt.t_ns[0]) & (vo.t_ns <= gt.t_ns[-1])
    if int(mask.sum()) < 12:
        return out
    vo_c, gt_c = common_camera_positions(vo, gt, camera)
    t_ns = vo.t_ns[mask]
    t = (t_ns - t_ns[0]) * 1e-9
    R_VW = umeyama(gt_c, vo_c, with_scale=True).R
    R_WC = quats_to_rots(gt.interpolate(t_ns).q) @ camera.T_BS[:3, :3]
    R_VC = quats_to_rots(vo.q[mask])
    down = np.array([0.0, 0.0, -1.0])
    # the VO's "down" (its orientation's, in V put onto W) seen in W through the true camera
    # orientation: a world-fixed error, as the filter's q_VW (in the camera frame the heading
    # changes would turn an accumulated tilt and read as drift)
    g_vo = np.einsum("nij,njk,k->ni", R_WC, np.transpose(R_VC, (0, 2, 1)), R_VW @ down)
    e = np.cross(down, g_vo)
    out["vo_tilt_max_deg"] = float(np.degrees(np.max(np.linalg.norm(e, axis=1))))
    if t[-1] >= 2.0 * tilt_lag_s:
        # D(L) = E|e(t + L) - e(t)|^2 = 2 q^2 L + 4 s^2 for a walk q plus white noise s per
        # axis: the difference of two lags leaves the walk alone
        d_long, lag_long = _mean_sq_increment(t, e, tilt_lag_s)
        d_short, lag_short = _mean_sq_increment(t, e, 1.0)
        q2 = (d_long - d_short) / (2.0 * (lag_long - lag_short))
        out["vo_tilt_random_walk"] = math.sqrt(max(q2, 0.0))
    w = int(min(window_s, t[-1] / 4.0) * 1e9)  # a short run: 4 windows
    c_ns, units = local_units(t_ns, vo_c, gt_c, w)
    c = c_ns * 1e-9
    lag = min(unit_lag_s, float(c[-1] - c[0]) / 2.0) if len(c) else 0.0
    if lag >= 2.0:
        out["unit_lag_s"] = lag
        lu = np.log(units)
        k = np.searchsorted(c, c + lag - 0.5)  # the local units are 1 s apart
        ok = k < len(c)
        du = lu[k[ok]] - lu[ok]
        width = 2.0 * w * 1e-9
        out["vo_unit_random_walk"] = float(np.sqrt(np.mean(du * du) / _box_lag(lag, width)))
    return out


def _box_lag(lag_s: float, width_s: float) -> float:
    """
    Var(A(t + L) - A(t)) / q^2 for A the mean of a random walk (rate q) over a window ``width_s``.

    L - W/3 for L >= W; L^2 / W * (1 - L / (3 W)) for L < W [s].
    """
    if lag_s >= width_s:
        return lag_s - width_s / 3.0
    return lag_s * lag_s / width_s * (1.0 - lag_s / (3.0 * width_s))


def _mean_sq_increment(t: Array, e: Array, lag_s: float) -> tuple[float, float]:
    """Mean |e(t + lag) - e(t)|^2 over (N, k) samples at stamps ``t`` (N,) [s], and the mean lag."""
    k = np.searchsorted(t, t + lag_s - 1e-6)
    ok = k < len(t)
    d = e[k[ok]] - e[ok]
    return float(np.mean(np.sum(d * d, axis=1))), float(np.mean(t[k[ok]] - t[ok]))


def increment_noise(vo: Trajectory, gt: Trajectory, camera: CameraConfig,
                    span_ns: tuple[int, int] | None = None, sum_n: int = 10,
                    max_gap: float = 2.5) -> dict[str, Any]:
    """
    Measure a VO's increment errors against the truth (what vo_increment_sigma_* model).

    ``vo``: camera poses of one VO map (VO frame and units); ``gt``: the body truth;
    ``span_ns``: only the VO stamps inside this (first, last) span [ns] (e.g. a span the filter
    will not fuse, to calibrate on held-out data). The unit λ is the GT -> VO Sim(3) scale over
    the poses used. Each increment k-1 -> k is the motion in camera k-1, as the filter's relative
    update measures it: the VO's ``R_VC'^T (p_VC - p_VC') / λ`` [m] and ``R_VC'^T R_VC`` against
    the truth's camera ``R_WC'^T (p_WC - p_WC')`` and ``R_WC'^T R_WC`` (``R_WC = R_WI R_IC``).
    Increments across a gap (more than ``max_gap`` x the median interval) are left out.

    Returns (None values when fewer than 20 increments):

    - ``vo_increment_sigma_total_m``: RMS translation error per axis [m];
    - ``vo_increment_sigma_p_m``, ``vo_increment_sigma_rel``: the per-axis variance fitted as
      sigma_p^2 + (sigma_rel * step)^2 (non-negative least squares on the axes' mean square error
      against the true step's squared length), the model of ``vo_increment_sigma_p`` and
      ``vo_increment_sigma_rel``; ``vo_increment_split_identifiable`` False when the steps are
      too alike (90th / 10th percentile under 2: a car at one speed) to tell the two apart,
      and then all of it is put in sigma_p;
    - ``vo_increment_sigma_theta_rad``: RMS rotation error per axis [rad];
    - ``vo_increment_lag1``: lag-1 autocorrelation of the translation error (mean of the axes);
    - ``vo_increment_sum_ratio``: the mean square error of the sum of ``sum_n`` consecutive
      increments over ``sum_n`` times that of one (1 for white errors; what correlated errors
      add to the λ information a filter reads from many increments);
    - ``vo_increment_step_median_m``, ``vo_increment_count``.
    """
    keys = ("vo_increment_sigma_total_m", "vo_increment_sigma_p_m", "vo_increment_sigma_rel",
            "vo_increment_split_identifiable", "vo_increment_sigma_theta_rad",
            "vo_increment_lag1", "vo_increment_sum_ratio", "vo_increment_step_median_m")
    out: dict[str, Any] = dict.fromkeys(keys) | {"vo_increment_count": 0}
    mask = (vo.t_ns >= gt.t_ns[0]) & (vo.t_ns <= gt.t_ns[-1])
    if span_ns is not None:
        mask &= (vo.t_ns >= span_ns[0]) & (vo.t_ns <= span_ns[1])
    if int(mask.sum()) < 21:
        return out
    t_ns = vo.t_ns[mask]
    vo_c, gt_c = common_camera_positions(vo, gt, camera, span_ns)
    lam = umeyama(gt_c, vo_c, with_scale=True).scale
    R_VC = quats_to_rots(vo.q[mask])
    R_WC = quats_to_rots(gt.interpolate(t_ns).q) @ camera.T_BS[:3, :3]
    dt = np.diff(t_ns).astype(np.float64)
    ok = dt <= max_gap * float(np.median(dt))
    d_vo = np.einsum("nji,nj->ni", R_VC[:-1], np.diff(vo_c, axis=0)) / lam
    d_gt = np.einsum("nji,nj->ni", R_WC[:-1], np.diff(gt_c, axis=0))
    e_all = d_vo - d_gt
    e = e_all[ok]
    if len(e) < 20:
        return out
    step = np.linalg.norm(d_gt[ok], axis=1)
    rel_vo = np.einsum("nji,njk->nik", R_VC[:-1], R_VC[1:])[ok]
    rel_gt = np.einsum("nji,njk->nik", R_WC[:-1], R_WC[1:])[ok]
    e_rot = so3_log_batch(rel_vo @ np.transpose(rel_gt, (0, 2, 1)))
    e2 = np.mean(e * e, axis=1)  # per-axis mean square of each increment
    ms = float(np.mean(e2))
    lo, hi = np.percentile(step, [10.0, 90.0])
    identifiable = bool(hi >= 2.0 * lo)
    if identifiable:
        coef, _ = nnls(np.column_stack([np.ones_like(step), step * step]), e2)
    else:
        coef = np.array([ms, 0.0])
    # the sum of n consecutive increments (one run of errors, no gap inside) against n single
    sums = np.array([e_all[k:k + sum_n].sum(axis=0)
                     for k in range(0, len(e_all) - sum_n + 1, sum_n)
                     if np.all(ok[k:k + sum_n])]).reshape(-1, 3)
    pair = ok[:-1] & ok[1:]  # consecutive increments, no gap between them
    a, b = e_all[:-1][pair], e_all[1:][pair]
    lag1 = [float(np.corrcoef(a[:, i], b[:, i])[0, 1]) for i in range(3)
            if len(a) > 2 and np.std(a[:, i]) > 0.0 and np.std(b[:, i]) > 0.0]
    out.update({
        "vo_increment_sigma_total_m": math.sqrt(ms),
        "vo_increment_sigma_p_m": float(np.sqrt(coef[0])),
        "vo_increment_sigma_rel": float(np.sqrt(coef[1])),
        "vo_increment_split_identifiable": identifiable,
        "vo_increment_sigma_theta_rad": float(np.sqrt(np.mean(e_rot * e_rot))),
        "vo_increment_lag1": float(np.mean(lag1)) if lag1 else None,
        "vo_increment_sum_ratio": (float(np.mean(sums * sums)) / (sum_n * ms)
                                   if len(sums) >= 5 and ms > 0.0 else None),
        "vo_increment_step_median_m": float(np.median(step)),
        "vo_increment_count": len(e),
    })
    return out
