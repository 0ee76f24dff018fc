"""
Lens distortion models (Kalibr's names), the one place that maps them to OpenCV.

- ``radtan`` (Kalibr ``radial-tangential``, ROS ``plumb_bob`` / ``rational_polynomial``):
  OpenCV's standard model, coefficients ``k1, k2, p1, p2[, k3[, k4, k5, k6]]``;
- ``equidistant`` (Kalibr ``equidistant``, ROS ``equidistant``; OpenCV ``cv2.fisheye``):
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` with ``theta``
  the angle from the optical axis, exactly 4 coefficients: wide-angle and action cameras.

Pixels: raw pixels are those of the image; ideal pixels those of a pinhole with the same K.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.io.errors import DataError

Array = NDArray[Any]

RADTAN = "radtan"
EQUIDISTANT = "equidistant"
# accepted spellings (Kalibr, ROS camera_info, OpenCV) -> the model
_MODEL_NAMES = {"radtan": RADTAN, "radial-tangential": RADTAN, "plumb_bob": RADTAN,
                "rational_polynomial": RADTAN, "pinhole": RADTAN, "none": RADTAN, "": RADTAN,
                "equidistant": EQUIDISTANT, "fisheye": EQUIDISTANT, "kannala_brandt": EQUIDISTANT}
_RADTAN_SIZES = (0, 4, 5, 8, 12, 14)  # the coefficient counts OpenCV accepts


def distortion_model(name: str, where: str) -> str:
    """Map a distortion model name to ``radtan`` or ``equidistant``; DataError names others."""
    model = _MODEL_NAMES.get(str(name).strip().lower())
    if model is None:
        raise DataError(where, f"distortion model '{name}' is not supported (radial-tangential, "
                               "plumb_bob, rational_polynomial, equidistant)")
    return model


def check_distortion(model: str, coefficients: Array, where: str) -> None:
    """Raise DataError (naming ``where``) if the coefficient count does not fit the model."""
    n = int(np.asarray(coefficients).size)
    if model == EQUIDISTANT and n not in (0, 4):
        raise DataError(where, f"equidistant distortion needs 4 coefficients k1..k4, got {n}")
    if model == RADTAN and n not in _RADTAN_SIZES:
        raise DataError(where, f"radial-tangential distortion needs 4, 5, 8, 12 or 14 "
                               f"coefficients, got {n}")


def undistort_pixels(uv: Array, K: Array, coefficients: Array, model: str) -> Array:
    """Raw pixels (N, 2) -> ideal pixels (N, 2) of a pinhole with the same K."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    D = np.asarray(coefficients, dtype=np.float64)
    if model == EQUIDISTANT:
        out = cv2.fisheye.undistortPoints(uv, K, D.reshape(4, 1), P=K)
    else:
        out = cv2.undistortPoints(uv, K, D, P=K)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def project_raw(p_C: Array, K: Array, coefficients: Array, model: str) -> Array:
    """Camera-frame points (N, 3), z > 0 -> raw (distorted) pixels (N, 2)."""
    p = np.asarray(p_C, dtype=np.float64).reshape(-1, 1, 3)
    zero = np.zeros(3)
    D = np.asarray(coefficients, dtype=np.float64)
    if model == EQUIDISTANT:
        out, _ = cv2.fisheye.projectPoints(p, zero, zero, K, D.reshape(4, 1))
    else:
        out, _ = cv2.projectPoints(p, zero, zero, K, D if D.size else None)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)
