"""
Corner detection for the VO: FAST corners spread over the whole image, ORB descriptors at pixels.

Real images are not evenly textured: on a street the strongest corners sit on tree crowns against
the sky and on the car ahead (EISATS: 300 of 340 ORB features there; both are poor to track),
while the road, the kerbs and the facades have weaker but stable corners. So corners are taken
in rounds over a coarse grid: the strongest of every cell first, then the second of every cell,
and so on. Rectified images (KITTI, EISATS) have a black border whose edge is a row of static
"corners"; :func:`valid_region_mask` removes it.

Pixels are raw image pixels (N, 2) float32 ``(x, y)``.
"""

from __future__ import annotations

from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

Array = NDArray[Any]

# ORB's descriptor pattern reaches this far from its centre; corners closer to an invalid pixel
# would describe the border [px]
_PATCH_RADIUS = 16


def valid_region_mask(image: NDArray[np.uint8], margin: int = _PATCH_RADIUS) -> NDArray[np.uint8]:
    """
    Return where corners may be detected: 255, else 0 (H, W) uint8.

    0 within ``margin`` px of the image edge or of a black (value 0) border that touches the
    edge (the rectification border).

    The border is found row by row and column by column: the run of zero pixels from each edge.
    """
    h, w = image.shape
    mask = np.zeros((h, w), np.uint8)
    mask[margin:h - margin, margin:w - margin] = 255
    nz = image > 0
    if nz.all() or not nz.any():
        return mask
    # per row: first and last non-zero column; per column: first and last non-zero row
    cols = np.arange(w)
    rows = np.arange(h)
    any_r = nz.any(axis=1)
    left = np.where(any_r, np.argmax(nz, axis=1), w)
    right = np.where(any_r, w - 1 - np.argmax(nz[:, ::-1], axis=1), -1)
    any_c = nz.any(axis=0)
    top = np.where(any_c, np.argmax(nz, axis=0), h)
    bottom = np.where(any_c, h - 1 - np.argmax(nz[::-1, :], axis=0), -1)
    inside = ((cols[None, :] >= left[:, None] + margin) & (cols[None, :] <= right[:, None] - margin)
              & (rows[:, None] >= top[None, :] + margin)
              & (rows[:, None] <= bottom[None, :] - margin))
    mask[~inside] = 0
    # a border that is not straight: keep ``margin`` px from its boundary along both axes
    return np.asarray(cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=1), dtype=np.uint8)


def free_mask(base: NDArray[np.uint8], existing: Array, radius: float) -> NDArray[np.uint8]:
    """Return ``base`` with discs of ``radius`` px cleared around ``existing`` (N, 2) pixels."""
    mask = base.copy()
    r = int(radius)
    for x, y in np.asarray(existing).astype(np.int32):
        cv2.circle(mask, (int(x), int(y)), r, 0, -1)
    return mask


def inside(pts: NDArray[np.float32], mask: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """Return which integer pixels (N, 2) (x, y) lie where ``mask`` is non-zero."""
    ij = np.asarray(pts).astype(np.int64)
    return np.asarray(mask[ij[:, 1], ij[:, 0]] > 0, dtype=bool)


class CornerDetector:
    """FAST corners, non-maximum suppressed on a fine grid and spread over a coarse one."""

    def __init__(self, threshold: int, min_distance_px: float, grid_px: float) -> None:
        """
        Set the detector up.

        ``threshold``: FAST threshold [grey levels]; ``min_distance_px``: at most one corner per
        cell of this size; ``grid_px``: the coarse cell size for the rounds [px].
        """
        self._fast = cv2.FastFeatureDetector.create(threshold=threshold, nonmaxSuppression=True)
        self._cell = max(float(min_distance_px), 1.0)
        self._grid = max(float(grid_px), self._cell)

    def detect(self, image: NDArray[np.uint8], mask: NDArray[np.uint8],
               limit: int) -> tuple[NDArray[np.float32], Array]:
        """Return up to ``limit`` corners (N, 2) float32 and their responses (N,), best first."""
        if limit <= 0:
            return np.zeros((0, 2), np.float32), np.zeros(0)
        return self.select(*self.corners(image, mask), limit)

    def corners(self, image: NDArray[np.uint8],
                mask: NDArray[np.uint8]) -> tuple[NDArray[np.float32], Array]:
        """
        Return every FAST corner inside ``mask``: pixels (N, 2) float32 and responses (N,).

        In OpenCV's order; a subset of them by :func:`inside` is what a smaller mask would give
        (FAST filters its corners by the mask after detecting).
        """
        kps = self._fast.detect(image, mask)
        if not kps:
            return np.zeros((0, 2), np.float32), np.zeros(0)
        pts = np.asarray(cv2.KeyPoint.convert(kps), dtype=np.float32).reshape(-1, 2)
        return pts, np.fromiter((k.response for k in kps), np.float64, len(kps))

    def select(self, pts: NDArray[np.float32], resp: Array,
               limit: int) -> tuple[NDArray[np.float32], Array]:
        """Return up to ``limit`` of the corners (N, 2) with responses (N,), spread, best first."""
        if limit <= 0 or not len(pts):
            return np.zeros((0, 2), np.float32), np.zeros(0)
        # the strongest corner per fine cell (of equals the first in the given order)
        fine = (pts[:, 1] // self._cell).astype(np.int64) * 100000 \
            + (pts[:, 0] // self._cell).astype(np.int64)
        order = _by_cell_then_response(fine, resp)
        f = fine[order]
        keep = order[np.r_[True, f[1:] != f[:-1]]]
        pts, resp = pts[keep], resp[keep]
        # rounds over the coarse grid: rank within the cell, then response
        coarse = (pts[:, 1] // self._grid).astype(np.int64) * 100000 \
            + (pts[:, 0] // self._grid).astype(np.int64)
        order = np.lexsort((-resp, coarse))  # by cell, strongest first within it
        cells = coarse[order]
        start = np.r_[0, np.nonzero(np.diff(cells))[0] + 1]
        rank = np.arange(len(order)) - np.repeat(start, np.diff(np.r_[start, len(order)]))
        chosen = order[np.lexsort((-resp[order], rank))][:limit]
        return pts[chosen], resp[chosen]


def _by_cell_then_response(cell: Array, resp: Array) -> Array:
    """
    Return the indices sorting by ``cell`` (N,) int64, then ``resp`` (N,) descending, then index.

    FAST's responses are whole grey levels (0-255): one stable sort of a combined integer key,
    2-3x faster than sorting twice; other responses take :func:`numpy.lexsort`.
    """
    r = resp.astype(np.int64)
    if len(r) and r.min() >= 0 and r.max() < 1024 and np.array_equal(r, resp):
        return np.argsort(cell * 1024 + (1023 - r), kind="stable")
    return np.lexsort((-resp, cell))


def descriptors_at(orb: Any, image: NDArray[np.uint8], raw: Array) -> tuple[Array, Array]:
    """
    ORB descriptors at raw pixels (N, 2): (indices that got one, (n, 32) uint8 descriptors).

    Computed at the base level with a fixed patch size, so a keyframe's check compares like
    with like; pixels too near the edge get none (ORB's border, ``orb.getEdgeThreshold()``).
    The key points are made in one call for the pixels inside a band one pixel wider than
    that border; when ORB keeps them all (it keeps their order) they are the answer, else
    each key point carries its index through ORB (the same descriptors either way).
    """
    raw = np.asarray(raw, dtype=np.float32).reshape(-1, 2)
    h, w = image.shape[:2]
    edge = int(orb.getEdgeThreshold())
    r = np.rint(raw)
    idx = np.flatnonzero((r[:, 0] >= edge - 1) & (r[:, 0] <= w - edge)
                         & (r[:, 1] >= edge - 1) & (r[:, 1] <= h - edge))
    if not len(idx):
        return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
    kps = cv2.KeyPoint.convert(cast(Any, raw[idx]), size=31.0, response=0.0, octave=0)
    out, desc = orb.compute(image, kps)
    if desc is not None and len(out) == len(idx):
        return idx.astype(np.int64), np.asarray(desc, np.uint8)
    kps = [cv2.KeyPoint(float(x), float(y), 31.0, -1, 0, 0, int(i))
           for i, (x, y) in zip(idx, raw[idx])]
    out, desc = orb.compute(image, kps)
    if desc is None or not out:
        return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
    return np.array([k.class_id for k in out], dtype=np.int64), np.asarray(desc, np.uint8)
