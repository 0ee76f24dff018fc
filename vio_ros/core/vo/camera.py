"""
Pinhole camera with optional distortion, as the VO uses it: radial-tangential or equidistant.

The VO tracks features on the raw image and does all geometry on undistorted ("ideal") pixel
coordinates: the pixel the point would have in a distortion-free camera with the same K.

The distortion models are those of :mod:`vio_ros.core.distortion`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.distortion import (
    RADTAN,
    check_distortion,
    distortion_model,
    project_raw,
    undistort_pixels,
)
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig

Array = NDArray[Any]  # float arrays and integer index arrays alike


@dataclass
class CameraModel:
    """
    Intrinsics K (3x3) [px], distortion coefficients (or empty), image size [px].

    ``model``: ``radtan`` (``[k1, k2, p1, p2, ...]``) or ``equidistant`` (``[k1..k4]``).
    """

    K: Array
    width: int
    height: int
    distortion: Array = field(default_factory=lambda: np.zeros(0))
    model: str = RADTAN

    def __post_init__(self) -> None:
        """Check the values; the error names the field."""
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.distortion = np.asarray(self.distortion, dtype=np.float64).ravel()
        if not (np.all(np.isfinite(self.K)) and self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise DataError("camera intrinsics", f"invalid K {self.K.tolist()}")
        if self.width <= 0 or self.height <= 0:
            raise DataError("camera resolution", f"{self.width}x{self.height} is not positive")
        if not np.all(np.isfinite(self.distortion)):
            raise DataError("camera distortion", "coefficients must be finite")
        self.model = distortion_model(self.model, "camera distortion model")
        check_distortion(self.model, self.distortion, "camera distortion")

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> CameraModel:
        """Build from a camera yaml (``intrinsics`` fx fy cx cy, ``distortion``, resolution)."""
        fx, fy, cx, cy = (float(v) for v in cfg.intrinsics)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return cls(K, int(cfg.resolution[0]), int(cfg.resolution[1]), cfg.distortion,
                   cfg.distortion_model)

    @property
    def distorted(self) -> bool:
        """Tell whether any distortion coefficient is non-zero."""
        return bool(self.distortion.size and np.any(self.distortion != 0.0))

    def undistort(self, uv: Array) -> Array:
        """Raw pixels (N, 2) -> ideal pixels (N, 2) (the same K, no distortion)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.distorted or len(uv) == 0:
            return uv.copy()
        return undistort_pixels(uv, self.K, self.distortion, self.model)

    def project_raw(self, p_C: Array) -> Array:
        """Camera-frame points (N, 3), z > 0 -> raw pixels (N, 2) (with the distortion)."""
        if not self.distorted:
            return self.project(np.asarray(p_C, dtype=np.float64).reshape(-1, 3))
        return project_raw(p_C, self.K, self.distortion, self.model)

    def project(self, p_C: Array) -> Array:
        """Camera-frame points (N, 3) -> ideal pixels (N, 2)."""
        uvw = p_C @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]

    def rays(self, uv: Array) -> Array:
        """Ideal pixels (N, 2) -> normalised image coordinates (N, 2) (z = 1)."""
        return (uv - self.K[:2, 2]) / np.array([self.K[0, 0], self.K[1, 1]])
