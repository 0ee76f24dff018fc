"""
The VO pose measurement model: camera pose in the VO frame V, position in VO units.

``z_p = lambda * R_VW (p_WC - p_pivot) + p_VW`` with ``p_WC = p_WI + R_WI p_IC``, and
``z_q = q_VW ⊗ q_WI ⊗ q_IC``. Residual ``r = [z_p - ẑ_p, Log(z_q ⊗ ẑ_q⁻¹)]`` (6,), the
rotation part expressed in V.

Deviation from the design notes (``lambda * (R_VW p_WC + p_VW)``, p_VW metric): here p_VW is the
VO-frame position of the pivot *in VO units*, outside the scale, and the scale pivots about a W
point ``p_pivot`` (a model constant, set when the vision frame is anchored). The VO's origin is
arbitrary; with p_VW inside the product, dz_p/ds = z_p scales about that arbitrary origin and a
scale error produces a position jump proportional to |z_p|. Here dz_p/ds = lambda R_VW (p_WC -
p_pivot): the scale pivots about the anchor, which keeps s and p decoupled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio_ros.core import state as st
from vio_ros.core.geometry import (
    Array,
    quat_multiply,
    quat_to_rot,
    skew,
    small_angle_error,
)
from vio_ros.core.state import NominalState


@dataclass
class PoseMeasurement:
    """
    One VO camera pose ``T_VC``.

    ``p_VC`` (3,) in VO units, ``q_VC`` [w, x, y, z], ``R`` optional 6x6 covariance of the
    residual (position in VO units^2 first, then rotation in rad^2, rotation expressed in V),
    ``map_id`` changes when the VO re-initialises (a new V frame).
    """

    t_ns: int
    p_VC: Array
    q_VC: Array
    R: Array | None = None
    map_id: int = 0
    unit_ns: tuple[int, int] | None = None  # stamps of the two frames one VO unit apart (the
    # VO's initial baseline): on a new map the filter measures that distance to set lambda


def predict(x: NominalState) -> tuple[Array, Array]:
    """Predicted measurement ``(ẑ_p (3,) [VO units], ẑ_q (4,))`` of the nominal state."""
    R_VW = quat_to_rot(x.q_VW)
    p_WC = x.p_WI + quat_to_rot(x.q_WI) @ x.p_IC
    z_p = x.scale * (R_VW @ (p_WC - x.p_pivot)) + x.p_VW
    z_q = quat_multiply(quat_multiply(x.q_VW, x.q_WI), x.q_IC)
    return z_p, z_q


def residual(x: NominalState, z: PoseMeasurement) -> Array:
    """Residual (6,) of measurement ``z`` against the nominal state ``x``."""
    z_p, z_q = predict(x)
    return np.concatenate([z.p_VC - z_p, small_angle_error(z.q_VC, z_q)])


def jacobian(x: NominalState) -> Array:
    """Jacobian H (6 x 28) of the residual's prediction w.r.t. the error state (global errors)."""
    lam = x.scale
    R_VW = quat_to_rot(x.q_VW)
    R_WI = quat_to_rot(x.q_WI)
    R_IC = quat_to_rot(x.q_IC)
    Rp_IC = R_WI @ x.p_IC
    p_WC = x.p_WI + Rp_IC
    d = p_WC - x.p_pivot
    Rp_WC = lam * (R_VW @ d)
    H = np.zeros((6, st.N_ERR))
    H[0:3, st.P] = lam * R_VW  # dr_p/ddp
    H[0:3, st.TH] = -lam * R_VW @ skew(Rp_IC)  # dr_p/ddth
    H[0:3, st.S] = Rp_WC  # dr_p/dds
    H[0:3, st.TH_VW] = -lam * R_VW @ skew(d)  # dr_p/ddth_VW (right perturbation, W)
    H[0:3, st.P_VW] = np.eye(3)  # dr_p/ddp_VW (VO units)
    H[0:3, st.P_IC] = lam * R_VW @ R_WI  # dr_p/ddp_IC
    H[3:6, st.TH] = R_VW  # dr_th/ddth
    H[3:6, st.TH_VW] = R_VW  # dr_th/ddth_VW
    H[3:6, st.TH_IC] = R_VW @ R_WI @ R_IC  # dr_th/ddth_IC (local)
    return H
