"""
Figures of a VO run on its own (no IMU): accuracy against truth, unit stability against a speed.

The VO's positions are camera centres in VO units; the truth's are camera centres in metres
(``common_camera_positions`` applies ``T_BS``). A Sim(3) (Umeyama) alignment per map removes the
VO's unknown frame and unit; what is left is its shape error.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vio_ros.core.evaluation.alignment import umeyama
from vio_ros.core.evaluation.fusion import common_camera_positions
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
