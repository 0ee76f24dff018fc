"""A timed pose sequence: the one container readers, writers and evaluation share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import Array, quat_slerp


@dataclass
class Trajectory:
    """
    Poses T_AB over time.

    ``t_ns`` (N,) int64 [ns], ``p`` (N, 3) position of B in A, ``q`` (N, 4) Hamilton [w, x, y, z]
    orientation q_AB.
    """

    t_ns: NDArray[np.int64]
    p: Array
    q: Array

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.p = np.asarray(self.p, dtype=np.float64).reshape(-1, 3)
        self.q = np.asarray(self.q, dtype=np.float64).reshape(-1, 4)
        if not (len(self.t_ns) == len(self.p) == len(self.q)):
            raise ValueError("t_ns, p and q must have the same length")

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def t_s(self) -> Array:
        """Stamps in seconds relative to the first pose (N,)."""
        return (self.t_ns - self.t_ns[0]).astype(np.float64) * 1e-9

    def interpolate(self, t_ns: NDArray[np.int64]) -> Trajectory:
        """Poses at ``t_ns`` (inside the span): linear position, slerp orientation."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        if len(t_ns) and (t_ns.min() < self.t_ns[0] or t_ns.max() > self.t_ns[-1]):
            raise ValueError("interpolation outside the trajectory's time span")
        idx = np.clip(np.searchsorted(self.t_ns, t_ns, side="right") - 1, 0, len(self) - 2)
        t0 = self.t_ns[idx]
        t1 = self.t_ns[idx + 1]
        alpha = np.where(t1 > t0, (t_ns - t0) / np.maximum(t1 - t0, 1), 0.0)
        p = self.p[idx] + alpha[:, None] * (self.p[idx + 1] - self.p[idx])
        q = np.array([quat_slerp(self.q[i], self.q[i + 1], float(a))
                      for i, a in zip(idx, alpha)]).reshape(-1, 4)
        return Trajectory(t_ns, p, q)
