"""
The VO's local map: 3-D points, the keyframe window, and what is done to them at a keyframe.

The map holds the points (in V, VO units) with their ORB descriptors, the keyframes of the
bundle-adjustment window (poses ``T_CV`` and the ideal pixels each saw), and, with
``reuse_map_points``, the points that left the window (retired) so they can be found again. A
keyframe's work on it (:class:`VisualOdometry` calls these in order):

1. :meth:`LocalMap.bundle_adjust`: the local BA over the window; observations with large errors
   are dropped and their points returned (the VO drops their tracks);
2. :meth:`LocalMap.rescale` (``ground_scale``): a similarity about a keyframe's centre;
3. :meth:`LocalMap.cull`: points no track or keyframe sees any more are deleted, or retired;
4. :meth:`LocalMap.match_retired`: retired points in front of the new keyframe are matched to its
   new ORB features by projection and descriptor, and join the map again, held by the BA.

No image work here: the VO detects, describes and tracks; the map only keeps geometry.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vio_ros.core.options import VoOptions
from vio_ros.core.vo import ba
from vio_ros.core.vo.arrays import unique_ints
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.retired import RetiredPoints
from vio_ros.core.vo.tracks import Keyframe

Array = NDArray[Any]  # float arrays and integer index arrays alike
_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1)


class LocalMap:
    """Points, descriptors and the keyframe window of one VO map (ids unique over the VO's life)."""

    def __init__(self, options: VoOptions) -> None:
        """Start empty; ``options``: the VO's (BA window, reuse of points)."""
        self.options = options
        self.points: dict[int, Array] = {}  # point id -> position in V (3,) [VO units]
        self.desc: dict[int, NDArray[np.uint8]] = {}  # point id -> ORB descriptor (32,)
        self.kfs: list[Keyframe] = []  # the BA window, oldest first
        # keyframe observations of tracks not yet triangulated: track id -> [(kf id, uv)]; they
        # join the point once it exists, so the local BA sees every view, not just two
        self.pending_obs: dict[int, list[tuple[int, Array]]] = {}
        # points that left the BA window (position in V, descriptor, keyframe id), oldest first,
        # and the revived ones, which the BA then holds fixed: the map's unit as it was when
        # they were made
        self.retired = RetiredPoints()
        self.views: dict[int, int] = {}  # most keyframes of one BA window that saw a point
        self.anchored: set[int] = set()
        self._next_point = 0
        self._next_kf = 0

    def clear(self) -> None:
        """Drop every point and keyframe (a new map; ids keep counting)."""
        self.pending_obs.clear()
        self.points.clear()
        self.desc.clear()
        self.retired.clear()
        self.anchored.clear()
        self.views.clear()
        self.kfs.clear()

    def successor(self) -> LocalMap:
        """Return an empty map with these options whose point and keyframe ids go on from here."""
        new = LocalMap(self.options)
        new._next_point, new._next_kf = self._next_point, self._next_kf
        return new

    def continue_ids(self, other: LocalMap) -> None:
        """Go on with ids past those ``other`` gave out (this map is in use again after it)."""
        self._next_point = max(self._next_point, other._next_point)
        self._next_kf = max(self._next_kf, other._next_kf)

    def new_keyframe_id(self) -> int:
        """Return a fresh keyframe id."""
        self._next_kf += 1
        return self._next_kf - 1

    def add_point(self, X: Array, desc: NDArray[np.uint8]) -> int:
        """Add a point at ``X`` (3,) in V with its descriptor; return its id."""
        pid = self._next_point
        self._next_point += 1
        self.points[pid] = np.asarray(X, dtype=np.float64)
        self.desc[pid] = desc
        return pid

    def positions(self, pids: NDArray[np.int64]) -> Array:
        """Return where the points ``pids`` (N,) are: (N, 3) in V."""
        return np.array([self.points[i] for i in pids])

    def push_keyframe(self, kf: Keyframe) -> None:
        """Append ``kf`` to the window, dropping the oldest beyond ``ba_window``."""
        self.kfs.append(kf)
        if len(self.kfs) > self.options.ba_window:
            self.kfs = self.kfs[-self.options.ba_window:]

    def bundle_adjust(self, K: Array) -> set[int] | None:
        """
        Run the local BA over the window (intrinsics ``K``); None when there is too little.

        Refines the free keyframes' poses and the points seen twice (or anchored: revived,
        held fixed); drops observations whose error after it exceeds twice
        ``max_reprojection_px`` and returns their points (no longer to be found again either).
        """
        o = self.options
        kfs = self.kfs
        if len(kfs) < 3:
            return None
        # each keyframe's observations as arrays (its dict's order): point ids and ideal pixels
        n_obs = [len(k.obs) for k in kfs]
        all_ids = np.fromiter((p for k in kfs for p in k.obs), np.int64, sum(n_obs))
        all_uv = np.array([uv for k in kfs for uv in k.obs.values()],
                          dtype=np.float64).reshape(-1, 2)
        all_kf = np.repeat(np.arange(len(kfs)), n_obs)
        ids, count = unique_ints(all_ids, return_counts=True)
        live = np.isin(ids, np.fromiter(self.points.keys(), np.int64, len(self.points)))
        anchored = np.isin(ids, np.fromiter(self.anchored, np.int64, len(self.anchored)))
        # a point needs two views to be refined; an anchored (revived, held) one constrains the
        # poses from one
        use = live & ((count >= 2) | anchored)
        pids_arr, count = ids[use], count[use]
        pids = pids_arr.tolist()
        views = self.views
        views.update(zip(pids, np.maximum([views.get(p, 0) for p in pids], count).tolist()))
        if len(pids) < 10:
            return None
        # the observations of the points used, keyframe by keyframe in each one's dict order
        at = np.minimum(np.searchsorted(pids_arr, all_ids), len(pids_arr) - 1)
        used = pids_arr[at] == all_ids
        obs_kf, obs_pt, obs_uv = all_kf[used], at[used], all_uv[used]
        fixed = np.zeros(len(kfs), dtype=bool)
        fixed[:min(o.ba_fixed, len(kfs) - 1)] = True
        problem = ba.BaProblem(
            np.array([k.R_CV for k in kfs]), np.array([k.t_CV for k in kfs]), fixed,
            np.array([self.points[p] for p in pids]), obs_kf, obs_pt, obs_uv, K,
            anchored[use], self._rotation_priors())
        res = ba.solve(problem, o.ba_max_iterations, cost_tolerance=o.ba_cost_tolerance)
        for ki, k in enumerate(kfs):
            k.R_CV, k.t_CV = res.R_CV[ki], res.t_CV[ki]
        self.points.update(zip(pids, res.points))  # each a row of the result, as before
        bad = res.errors > o.max_reprojection_px * 2
        for m in np.nonzero(bad)[0]:
            p = pids[int(obs_pt[m])]
            kfs[int(obs_kf[m])].obs.pop(p, None)
        bad_pts = {pids[int(obs_pt[m])] for m in np.nonzero(bad)[0]}
        for p in bad_pts:
            self.views.pop(p, None)  # not to be found again either
            for k in kfs:
                k.obs.pop(p, None)
        return bad_pts

    def _rotation_priors(self) -> ba.RotationPriors | None:
        """Return the window's gyro rotations between consecutive keyframes (``ba_gyro_prior``)."""
        o = self.options
        if not o.ba_gyro_prior:
            return None
        at = {k.id: n for n, k in enumerate(self.kfs)}
        pairs = [(at[k.gyro_ref], n, k.R_gyro, max(k.gyro_sigma_rad, o.ba_gyro_prior_min_sigma_rad))
                 for n, k in enumerate(self.kfs) if k.R_gyro is not None and k.gyro_ref in at]
        if not pairs:
            return None
        i, j, R, sig = zip(*pairs)
        return ba.RotationPriors(np.array(i, np.int64), np.array(j, np.int64), np.array(R),
                                 1.0 / np.array(sig) ** 2)

    def rescale(self, f: float, p_VC: Array) -> None:
        """Scale every live point and keyframe centre by ``f`` about ``p_VC`` (3,) in V."""
        for pid, X_V in self.points.items():
            self.points[pid] = p_VC + f * (X_V - p_VC)
        for k in self.kfs:
            p_VK = -k.R_CV.T @ k.t_CV
            k.t_CV = -k.R_CV @ (p_VC + f * (p_VK - p_VC))

    def cull(self, live: set[int]) -> None:
        """
        Delete the points neither a track (``live`` ids) nor a window keyframe sees.

        With ``reuse_map_points`` those seen by ``reuse_min_views`` keyframes of one window are
        retired instead (at most ``reuse_max_points``, oldest dropped first).
        """
        o = self.options
        live = set(live)
        for k in self.kfs:
            live.update(k.obs)
        for pid in [p for p in self.points if p not in live]:
            if o.reuse_map_points and self.views.get(pid, 0) >= o.reuse_min_views:
                self.retired[pid] = (self.points[pid], self.desc[pid], self.kfs[-1].id)
            self.views.pop(pid, None)
            self.anchored.discard(pid)
            del self.points[pid]
            del self.desc[pid]
        while len(self.retired) > o.reuse_max_points:
            self.retired.pop_oldest()

    def retired_in_view(self, camera: CameraModel) -> tuple[NDArray[np.int64], Array]:
        """
        Retired points inside the newest keyframe's image: ids (N,), ideal pixels (N, 2).

        Only those retired at least ``reuse_min_keyframes`` keyframes ago, in front of it.
        """
        o = self.options
        kf = self.kfs[-1]
        pids, X, kf_ids = self.retired.columns()
        old = kf.id - kf_ids >= o.reuse_min_keyframes
        pids, X = pids[old], X[old]
        if len(pids) == 0:
            return pids, np.zeros((0, 2))
        p_C = X @ kf.R_CV.T + kf.t_CV
        front = p_C[:, 2] > 1e-6
        uv = np.full((len(pids), 2), -1e9)
        uv[front] = camera.project(p_C[front])
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) \
            & (uv[:, 1] < camera.height)
        return pids[inside], uv[inside]

    def match_retired(self, pids: NDArray[np.int64], uv: Array, kp_uv: Array,
                      kp_desc: NDArray[np.uint8]) -> list[tuple[int, int]]:
        """
        Match retired points to the newest keyframe's new features; revive the matched ones.

        ``pids`` (N,), ``uv`` (N, 2): the points in view (:meth:`retired_in_view`);
        ``kp_uv`` (M, 2) ideal pixels and ``kp_desc`` (M, 32) of the features. A point takes the
        feature within ``reuse_radius_px`` with the best descriptor, under
        ``reuse_max_distance`` bits and clearly better than the second best; a feature goes to
        one point at most. The matched points rejoin the map (anchored, seen by the keyframe).
        Returns (feature index, point id) pairs.
        """
        o = self.options
        kf = self.kfs[-1]
        near = cKDTree(kp_uv).query_ball_point(uv, r=o.reuse_radius_px)
        counts = np.fromiter((len(js) for js in near), np.int64, len(near))
        if not counts.sum():
            return []
        # every candidate pair's Hamming distance at once; per point, its pairs by distance
        # (ties in the order the tree returned them)
        cand = np.repeat(np.arange(len(near)), counts)
        feat = np.fromiter((j for js in near for j in js), np.int64, int(counts.sum()))
        dist = _POPCOUNT[np.bitwise_xor(kp_desc[feat],
                                        self.retired.descriptors(pids[cand]))].sum(axis=1)
        order = np.lexsort((dist, cand))
        seen = np.nonzero(counts)[0]
        first = (np.cumsum(counts) - counts)[seen]
        best = dist[order[first]]
        second = dist[order[np.minimum(first + 1, len(order) - 1)]]
        ok = (best <= o.reuse_max_distance) & ~((counts[seen] > 1) & (best > 0.8 * second))
        # (distance, candidate, feature)
        found = sorted(zip(best[ok].tolist(), seen[ok].tolist(), feat[order[first[ok]]].tolist()))
        used: set[int] = set()
        pairs: list[tuple[int, int]] = []
        for _, c, j in found:
            if j in used:
                continue
            used.add(j)
            pid = int(pids[c])
            Xp, d_ref, _ = self.retired.pop(pid)
            self.points[pid], self.desc[pid] = Xp, d_ref
            self.anchored.add(pid)
            kf.obs[pid] = kp_uv[j]
            pairs.append((j, pid))
        return pairs
