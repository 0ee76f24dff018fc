"""
The road under a ground vehicle's camera: a plane fit to map points, for the VO's unit.

A camera rigidly mounted on a ground vehicle stays at one height above the road. The height of
the camera above the road plane, measured in VO units at every keyframe, therefore measures the
map's unit: if it shrinks by 3 %, the map has grown by 3 % (scale drift). :class:`GroundScale`
turns the heights into a per-keyframe similarity correction that holds the unit it had over the
first keyframes. Nothing here is metric: the reference height is in VO units, so the filter still
estimates lambda.

Frames: points ``p_C`` in the keyframe's camera frame; ``down_C`` is the direction of the road's
normal (towards the road) in that frame, e.g. +y for a forward-looking camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[Any]


@dataclass
class GroundPlane:
    """
    A road plane in the camera frame.

    ``normal_C`` (3,): unit normal towards the road; ``height``: the camera's distance to it [VO
    units]; ``inliers``: points on it; ``rms``: their RMS distance to it [VO units].
    """

    normal_C: Array
    height: float
    inliers: int
    rms: float


def fit_ground_plane(p_C: Array, down_C: Array, max_tilt_deg: float, inlier_ratio: float,
                     min_points: int, max_depth_ratio: float = 15.0, iterations: int = 64,
                     seed: int = 0) -> GroundPlane | None:
    """
    Fit the road plane to points ``p_C`` (N, 3) in the camera frame by RANSAC (None if none).

    Only points below the camera (along ``down_C``, unit 3-vector) take part; a candidate plane's
    normal must be within ``max_tilt_deg`` of ``down_C`` (facades and walls are not roads).
    Inliers lie within ``inlier_ratio`` times the candidate's height of it and closer than
    ``max_depth_ratio`` heights along the optical axis (a far point's triangulated height is too
    noisy, and the road there may already climb); the best candidate needs ``min_points`` of them
    and is refined by least squares (SVD) on them. ``seed`` makes the sampling deterministic.
    """
    down = np.asarray(down_C, dtype=np.float64)
    down = down / np.linalg.norm(down)
    pts = np.asarray(p_C, dtype=np.float64).reshape(-1, 3)
    pts = pts[(pts @ down > 0) & np.all(np.isfinite(pts), axis=1)]
    if len(pts) < max(min_points, 3):
        return None
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    rng = np.random.default_rng(seed)
    # every candidate at once: the same draws, in the same order, as one plane per iteration
    idx = np.array([rng.choice(len(pts), 3, replace=False) for _ in range(iterations)])
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.sqrt(np.einsum("ij,ij->i", n, n))
    ok = norm >= 1e-12
    n = n[ok] / norm[ok, None]
    n[n @ down < 0] *= -1.0  # towards the road
    h = np.einsum("ij,ij->i", n, a[ok])
    good = (n @ down >= cos_tilt) & (h > 0)
    n, h = n[good], h[good]
    best: Array | None = None
    if len(n):
        inl = (np.abs(pts @ n.T - h) < inlier_ratio * h) & (pts[:, 2:3] < max_depth_ratio * h)
        best = inl[:, int(np.argmax(inl.sum(axis=0)))]  # the first of the most supported
    if best is None or best.sum() < min_points:
        return None
    q = pts[best]
    centre = q.mean(axis=0)
    n = _towards(np.linalg.svd(q - centre)[2][2], down)
    h = float(n @ centre)
    if n @ down < cos_tilt or h <= 0:
        return None
    d = q @ n - h
    return GroundPlane(n, h, len(q), float(np.sqrt(np.mean(d**2))))


def _towards(n: Array, down: Array) -> Array:
    """Return the unit normal ``n`` (3,) flipped, if needed, to point towards the road."""
    return -n if n @ down < 0 else n


class GroundScale:
    """
    The unit correction of one map from its keyframes' camera heights.

    The first ``reference_keyframes`` successful fits set the reference height (their median).
    Afterwards a fit whose height is more than ``max_deviation`` (relative) off the reference is
    ignored: the correction holds the map near it, so such a fit found something else (a crossing
    road at another level, a ramp, a kerb). The measured height is the median of the last three
    fits kept; it gives a factor ``(reference / height) ** gain``, clipped to ``1 ± max_step``, by
    which the VO scales its local map about the current camera.
    """

    def __init__(self, reference_keyframes: int, gain: float, max_step: float,
                 max_deviation: float = 0.15) -> None:
        self.reference_keyframes = reference_keyframes
        self.gain = gain
        self.max_step = max_step
        self.max_deviation = max_deviation
        self._recent: list[float] = []
        self.ignored = 0  # fits too far off the reference
        self._first: list[float] = []
        self.reference: float | None = None

    def factor(self, plane: GroundPlane | None) -> float:
        """Return the scale factor to apply to the map after this keyframe (1 when none)."""
        if plane is None:
            return 1.0
        if self.reference is None:
            self._first.append(plane.height)
            if len(self._first) >= self.reference_keyframes:
                self.reference = float(np.median(self._first))
            return 1.0
        if abs(math.log(plane.height / self.reference)) > math.log1p(self.max_deviation):
            self.ignored += 1
            return 1.0
        self._recent = [*self._recent[-2:], plane.height]
        f = (self.reference / float(np.median(self._recent))) ** self.gain
        return float(np.clip(f, 1.0 - self.max_step, 1.0 + self.max_step))
