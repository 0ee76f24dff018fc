"""
IMU white-noise densities measured from the data, to check (and replace) datasheet figures.

A consumer IMU on a drone or in a hand sees vibration many times its datasheet noise (the GoPro
clips here: 5-25x); to the filter that vibration is noise. The white-noise density is measured
from the sample-to-sample differences, which remove the slow motion: for white noise of
per-sample std sigma, a difference has std sqrt(2) sigma, and the density is sigma / sqrt(rate).
A robust std (1.4826 MAD) per axis, the median over the axes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from vio_ros.core.io.formats import ImuData
from vio_ros.core.options import ImuNoise


@dataclass
class NoiseCheck:
    """Measured densities, the configured ones (times the filter's inflation), the verdict."""

    gyro_density: float  # measured [rad/s/sqrt(Hz)]
    accel_density: float  # measured [m/s^2/sqrt(Hz)]
    gyro_configured: float  # configured x inflation [rad/s/sqrt(Hz)]
    accel_configured: float  # configured x inflation [m/s^2/sqrt(Hz)]
    rate_hz: float  # measured sample rate [Hz]
    contradicted: bool  # a measured density above ``factor`` x the configured one

    def adopted(self, noise: ImuNoise, inflation: float) -> ImuNoise:
        """``noise`` with each contradicted density replaced so that x inflation = measured."""
        out = dataclasses.replace(noise)
        if self.gyro_density > self.gyro_configured:
            out.gyro_noise_density = self.gyro_density / inflation
        if self.accel_density > self.accel_configured:
            out.accel_noise_density = self.accel_density / inflation
        return out


def _density(x: np.ndarray, rate_hz: float) -> float:
    d = np.diff(x, axis=0)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    sigma = 1.4826 * mad / math.sqrt(2.0)  # per-sample std of the white part, per axis
    return float(np.median(sigma) / math.sqrt(rate_hz))


def check_noise(imu: ImuData, noise: ImuNoise, inflation: float,
                factor: float = 2.0) -> NoiseCheck | None:
    """Measure the densities of ``imu`` and compare with ``noise`` x ``inflation``."""
    if len(imu) < 50:
        return None
    dt = np.diff(imu.t_ns) * 1e-9
    rate = 1.0 / float(np.median(dt))
    g, a = _density(imu.w, rate), _density(imu.a, rate)
    gc, ac = noise.gyro_noise_density * inflation, noise.accel_noise_density * inflation
    return NoiseCheck(g, a, gc, ac, rate, g > factor * gc or a > factor * ac)
