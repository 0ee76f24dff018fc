"""
The VO's data: feature tracks (row-aligned arrays) and keyframes with their observations.

Pixels: ``raw`` are image pixels, ``uv`` ideal (undistorted) pixels with the same K. Poses are
``T_CV`` = (``R_CV``, ``t_CV``): the vision frame V in the camera, positions in VO units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[Any]  # float arrays and integer index arrays alike


@dataclass
class Keyframe:
    """A keyframe: id, pose T_CV, the map points it observes (id -> ideal pixel (2,)), stamp."""

    id: int
    R_CV: Array
    t_CV: Array
    obs: dict[int, Array] = field(default_factory=dict)  # map point id -> ideal pixel (2,)
    t_ns: int = -1  # the frame's stamp [ns]
    # the gyro's rotation of this camera in the previous keyframe's (``gyro_ref``, its id):
    # R_{C_ref C_this} (3x3) and its error [rad], or None (``ba_gyro_prior``)
    R_gyro: Array | None = None
    gyro_sigma_rad: float = 0.0
    gyro_ref: int = -1


class GyroRotation(NamedTuple):
    """A frame's gyro rotation with its bias removed, for the local BA's rotation priors."""

    R_prev_cur: Array  # R_{C_prev C_cur} (3x3): this camera frame in the previous one
    sigma_rad: float  # its error (bias uncertainty and noise over the interval), 1 sigma [rad]

    def then(self, nxt: GyroRotation) -> GyroRotation:
        """Return this rotation followed by ``nxt`` (the next frame's); the errors add up."""
        return GyroRotation(self.R_prev_cur @ nxt.R_prev_cur, self.sigma_rad + nxt.sigma_rad)


@dataclass
class Tracks:
    """Feature tracks of the current frame (row-aligned arrays)."""

    raw: NDArray[np.float32]  # (N, 2) raw pixels
    uv: Array  # (N, 2) ideal pixels
    mp: NDArray[np.int64]  # (N,) map point id, -1 if none
    anchor_kf: NDArray[np.int64]  # (N,) keyframe of the first observation, -1 if none
    anchor_uv: Array  # (N, 2) ideal pixels there
    desc: NDArray[np.uint8]  # (N, 32) ORB descriptor at detection
    tid: NDArray[np.int64]  # (N,) track id (unique over the VO's life)

    @classmethod
    def empty(cls) -> Tracks:
        """No tracks."""
        return cls(np.zeros((0, 2), np.float32), np.zeros((0, 2)), np.zeros(0, np.int64),
                   np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 32), np.uint8),
                   np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.mp)

    def select(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> Tracks:
        """Return the rows ``keep`` (a mask or indices) as new tracks."""
        return Tracks(self.raw[keep], self.uv[keep], self.mp[keep], self.anchor_kf[keep],
                      self.anchor_uv[keep], self.desc[keep], self.tid[keep])

    def extend(self, other: Tracks) -> Tracks:
        """Return these tracks followed by ``other``'s."""
        return Tracks(np.vstack([self.raw, other.raw]), np.vstack([self.uv, other.uv]),
                      np.concatenate([self.mp, other.mp]),
                      np.concatenate([self.anchor_kf, other.anchor_kf]),
                      np.vstack([self.anchor_uv, other.anchor_uv]),
                      np.vstack([self.desc, other.desc]), np.concatenate([self.tid, other.tid]))


def invert(R: Array, t: Array) -> tuple[Array, Array]:
    """Invert a rigid transform (R, t) -> (R', -R' t)."""
    return R.T, -R.T @ t
