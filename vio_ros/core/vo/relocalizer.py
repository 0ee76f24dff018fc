"""
Finding a lost map again: the VO's recovery before (and beside) a new initialisation.

When tracking fails (too few PnP inliers: a dark or blurred frame, a passing truck, a frame
dropped upstream), a new map would bring a new unit, and the filter would have to learn λ again.
So the VO keeps the lost map for ``relocalize_max_s`` as a :class:`LostMap`, with the last
frame it tracked and that frame's mapped tracks, and dead-reckons the camera on (the gyro's
rotation between frames when given, else the last frame-to-frame rotation; the last translation
per frame). On every frame in that time, :func:`relocalize` tracks those pixels from the last
tracked frame straight into the new one with the VO's forward-backward KLT, each starting where
its map point projects from the dead-reckoned pose, and solves PnP with RANSAC from that pose.
With enough inliers after a motion-only refinement (``relocalize_min_ratio`` of the lost
frame's mapped tracks, at least ``min_tracked_points``) the VO goes on in the same
map (same ``map_id``, same unit). The new map's initialisation runs on the same frames
meanwhile; whichever succeeds first wins.

(Matching the lost map's points by ORB descriptor, as retired points are found again, was tried
first and found too few matches: on a rendered street a point's descriptor at detection differs
from one at its tracked pixel several keyframes later by 65 of 256 bits (median), and FAST's
corners lie 2.8 px from the tracked pixels (median); 10 matches of 293 points in view.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.options import VoOptions
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.ground import GroundScale
from vio_ros.core.vo.local_map import LocalMap
from vio_ros.core.vo.pnp import solve_pnp
from vio_ros.core.vo.tracker import KltTracker

Array = NDArray[Any]


@dataclass
class LostMap:
    """
    A map the VO lost, kept to be found again.

    ``R_CV`` (3, 3), ``t_CV`` (3,) [VO units]: the dead-reckoned camera pose (advanced by
    :meth:`advance` each frame); ``vel``: the last frame-to-frame motion ``T_{C_k C_k-1}``
    (R, t) before the loss, or None; ``t_ns``: the stamp of the frame that lost it [ns];
    ``image``: the last frame tracked in it, ``raw`` (N, 2) float32 the raw pixels there of
    the tracks with a map point, ``pids`` (N,) their points.
    """

    map: LocalMap
    map_id: int
    R_CV: Array
    t_CV: Array
    vel: tuple[Array, Array] | None
    t_ns: int
    ground: GroundScale | None
    unit_ns: tuple[int, int] | None
    image: NDArray[np.uint8]
    raw: NDArray[np.float32]
    pids: NDArray[np.int64]

    def advance(self, R_cur_prev: Array | None) -> None:
        """Dead-reckon one frame: ``R_cur_prev`` (3, 3) the gyro's ``R_{C_cur C_prev}``, or None."""
        self.R_CV, self.t_CV = predict_pose(self.R_CV, self.t_CV, self.vel, R_cur_prev)


def predict_pose(R_CV: Array, t_CV: Array, vel: tuple[Array, Array] | None,
                 R_cur_prev: Array | None) -> tuple[Array, Array]:
    """
    Predict the next frame's ``T_CV`` from this one's (R (3, 3), t (3,) [VO units]).

    ``vel``: the last frame-to-frame motion ``T_{C_k C_k-1}`` (R, t), or None (no motion);
    ``R_cur_prev`` (3, 3): the gyro's rotation between the frames, used instead of vel's.
    """
    R_rel, t_rel = vel if vel is not None else (np.eye(3), np.zeros(3))
    if R_cur_prev is not None:
        R_rel = R_cur_prev
    return R_rel @ R_CV, R_rel @ t_CV + t_rel


@dataclass
class Relocalization:
    """
    A lost map found again: the camera pose and the tracks that found it.

    ``R_CV`` (3, 3), ``t_CV`` (3,): the refined pose; ``raw`` (N, 2) float32 the inlier tracks'
    raw pixels in the new frame, ``uv`` (N, 2) their ideal pixels, ``pids`` (N,) their map
    points, ``X`` (N, 3) the points' positions in V.
    """

    R_CV: Array
    t_CV: Array
    raw: NDArray[np.float32]
    uv: Array
    pids: NDArray[np.int64]
    X: Array


def relocalize(lost: LostMap, image: NDArray[np.uint8], camera: CameraModel, klt: KltTracker,
               options: VoOptions) -> Relocalization | None:
    """
    Find ``lost`` in ``image`` (H, W) uint8, from its dead-reckoned pose.

    Two passes: the tracks start where the dead-reckoned pose projects their points, then,
    from the pose that pass found, again (a guess several frames old can be tens of pixels off,
    and the tracks it loses the found pose brings back). Returns None when too few tracks
    survive KLT, RANSAC and the refinement.
    """
    if len(lost.pids) < options.min_tracked_points:
        return None
    X = lost.map.positions(lost.pids)
    first = _pass(lost, X, lost.R_CV, lost.t_CV, image, camera, klt, options)
    if first is None:
        return None
    second = _pass(lost, X, first.R_CV, first.t_CV, image, camera, klt, options)
    return second if second is not None and len(second.pids) >= len(first.pids) else first


def _pass(lost: LostMap, X_all: Array, R_CV: Array, t_CV: Array, image: NDArray[np.uint8],
          camera: CameraModel, klt: KltTracker, options: VoOptions) -> Relocalization | None:
    """One KLT + PnP pass from the pose (R_CV, t_CV); None with fewer inliers than ``need``."""
    o = options
    need = max(o.min_tracked_points, int(np.ceil(o.relocalize_min_ratio * len(lost.pids))))
    p_C = X_all @ R_CV.T + t_CV
    front = p_C[:, 2] > 1e-6
    if np.count_nonzero(front) < need:
        return None
    raw0, X, pids = lost.raw[front], X_all[front], lost.pids[front]
    guess = camera.project_raw(p_C[front]).astype(np.float32)
    nxt, ok = klt.track(lost.image, image, raw0, guess)
    if np.count_nonzero(ok) < need:
        return None
    raw, X, pids = nxt[ok], X[ok], pids[ok]
    uv = camera.undistort(raw)
    pose = solve_pnp(X, uv, camera.K, R_CV, t_CV, o.ransac_threshold_px * 2, need, 200)
    if pose is None:
        return None
    R, t, good = pose
    return Relocalization(R, t, raw[good], uv[good], pids[good], X[good])
