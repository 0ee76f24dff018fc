"""
Telling a VO whose frame jumped from a VO that is putting out junk.

A run of gated pose updates has two causes that call for opposite actions. The VO may have
jumped (relocalised with an offset, a map merged, a frame corrected) and then tracks on
consistently in its new frame: the filter should re-anchor V there. Or the VO is faulty (frozen
at one pose, reporting zeros or garbage while it has lost track): the filter should coast on the
IMU and wait, because anchoring V on junk throws away what it knows (on the simulated drive, 20
far-off poses in 2 s caused 16 re-anchors and ended lambda 22 % off; 40 drove it to 0.03).

The test: after a jump the gated poses ``z_k`` still follow the filter's predictions ``h_k``
through one similarity, ``z_k = c Q h_k + a`` (an offset, a rotation of the frame, and the
ratio of the VO's unit to the filter's lambda, which is what a wrong lambda looks like). Junk
does not: a frozen VO has c = 0, garbage a residual as large as its spread.
"""

from __future__ import annotations

import math

import numpy as np

from vio_ros.core.evaluation.alignment import umeyama
from vio_ros.core.geometry import Array
from vio_ros.core.options import FilterOptions


def jump_is_coherent(z: Array, h: Array, sigma: float, options: FilterOptions) -> bool:
    """
    Return whether gated VO positions ``z`` (N, 3) follow predictions ``h`` (N, 3) as a jump.

    Both in VO units; ``sigma``: the positions' measurement std [VO units] (a floor on the
    residual and on motion worth measuring). True when the best similarity ``z = c Q h + a``
    has ``c`` within ``jump_min_ratio``-``jump_max_ratio`` and an RMS residual within
    ``jump_max_residual`` of the poses' RMS spread plus ``3 sigma``. With the filter's
    predictions not moving beyond that floor (a standstill) it is the VO's own spread that
    decides: a pure offset is a jump. Fewer than 3 poses cannot be told apart: True (the
    re-anchor as before the test). Non-finite positions: False.
    """
    z = np.asarray(z, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    if len(z) < 3:
        return True
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(h))):
        return False
    with np.errstate(over="ignore", invalid="ignore"):
        zc, hc = z - z.mean(axis=0), h - h.mean(axis=0)
        spread_z = math.sqrt(float(np.mean(np.sum(zc * zc, axis=1))))
        spread_h = math.sqrt(float(np.mean(np.sum(hc * hc, axis=1))))
    if not (math.isfinite(spread_z) and math.isfinite(spread_h)):
        return False  # beyond float range: junk
    floor = 3.0 * max(sigma, 0.0)
    if spread_h <= floor:  # the filter sees no motion: the VO must not move either
        return spread_z <= floor
    fit = umeyama(h, z)
    if not options.jump_min_ratio <= fit.scale <= options.jump_max_ratio:
        return False
    d = fit.apply(h) - z
    rms = math.sqrt(float(np.mean(np.sum(d * d, axis=1))))
    return rms <= options.jump_max_residual * spread_z + floor
