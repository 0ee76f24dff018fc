"""Least-squares alignment of point sets: Sim(3) / SE(3) (Umeyama 1991) and position+yaw."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
