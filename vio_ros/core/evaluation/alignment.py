"""Least-squares alignment of point sets: Sim(3) / SE(3) (Umeyama 1991) and position+yaw."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import Array


@dataclass
class Alignment:
    """``y ≈ scale * R @ x + t`` for aligned point sets x -> y."""

    R: Array  # (3, 3)
    t: Array  # (3,)
    scale: float

    def apply(self, x: Array) -> Array:
        """Transform points (N, 3)."""
        return self.scale * x @ self.R.T + self.t


def umeyama(x: Array, y: Array, with_scale: bool = True, yaw_only: bool = False) -> Alignment:
    """
    Best ``y ≈ s R x + t`` for (N, 3) point sets (N >= 3).

    ``with_scale=False`` gives SE(3); ``yaw_only=True`` restricts R to rotations about z
    (position + yaw alignment of gravity-aligned frames, 4 DoF; implies no scale).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or len(x) < 3:
        raise ValueError("umeyama needs two (N, 3) point sets with N >= 3")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    if yaw_only:
        C = yc[:, :2].T @ xc[:, :2]
        yaw = np.arctan2(C[1, 0] - C[0, 1], C[0, 0] + C[1, 1])
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Alignment(R, my - R @ mx, 1.0)
    cov = yc.T @ xc / len(x)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = 1.0
    if with_scale:
        var_x = float(np.mean(np.sum(xc * xc, axis=1)))
        scale = float(np.trace(np.diag(D) @ S) / var_x)
    return Alignment(R, my - scale * R @ mx, scale)


def ate_rms(x: Array, y: Array, alignment: Alignment) -> float:
    """RMS of |alignment(x) - y| over (N, 3) point sets."""
    d = alignment.apply(x) - y
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def consistent_pairs(x: Array, y: Array, ratio: float = 30.0, floor_share: float = 0.01,
                     rounds: int = 10) -> NDArray[np.bool_]:
    """
    Which pairs of (N, 3) point sets x -> y agree with one Sim(3) (N,) bool; all for N < 3.

    For truth metrics over a VO that put out junk for a while (frozen, zeros, far off): such
    poses would pull the GT -> VO similarity, hence the "true" scale, wherever they are.

    - Pairs that are not finite, or whose x or y lies beyond 100 times the median distance
      from the median point, are out from the start.
    - A start junk cannot pull (least trimmed squares, concentration steps): the half of the
      pairs that fits its own similarity best.
    - Then, in turns until nothing changes, a pair is in when its residual against the fit of
      those in is within ``ratio`` times their median residual, or ``floor_share`` of their RMS
      spread in y if more.

    A VO without junk loses nothing: its residuals are a smooth drift (EuRoC V1_02's and KITTI
    00 S-PTAM's poses, whole and the sweeps' segments: the largest 5.0 medians).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    keep = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
    if len(x) < 3:
        return np.ones(len(x), dtype=bool)
    with np.errstate(over="ignore", invalid="ignore"):
        for pts in (x, y):
            if int(keep.sum()) < 3:
                return keep
            d = np.linalg.norm(pts - np.median(pts[keep], axis=0), axis=1)
            keep &= d <= 100.0 * max(float(np.median(d[keep])), 1e-12)
    idx = np.nonzero(keep)[0]
    if len(idx) < 3:
        return keep
    half = max(3, (len(idx) + 1) // 2)
    sub = idx
    for _ in range(rounds):
        fit = umeyama(x[sub], y[sub])
        res = np.linalg.norm(fit.apply(x[idx]) - y[idx], axis=1)
        best = np.sort(idx[np.argsort(res)[:half]])
        if np.array_equal(best, sub):
            break
        sub = best
    keep = np.zeros(len(x), dtype=bool)
    keep[sub] = True
    for _ in range(rounds):
        fit = umeyama(x[keep], y[keep])
        with np.errstate(over="ignore", invalid="ignore"):  # junk beyond float range: inf
            res = np.linalg.norm(fit.apply(x) - y, axis=1)
        yc = y[keep] - y[keep].mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum(yc * yc, axis=1))))
        limit = max(ratio * float(np.median(res[keep])), floor_share * spread)
        new = np.isfinite(res) & (res <= limit)
        if int(new.sum()) < 3 or np.array_equal(new, keep):
            break
        keep = new
    return keep
