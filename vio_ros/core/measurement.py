"""The VO pose measurement model: camera pose in the VO frame V, position in VO units.

``z_p = lambda * R_VW p_WC + p_VW`` with ``p_WC = p_WI + R_WI p_IC``, and
``z_q = q_VW ⊗ q_WI ⊗ q_IC``. Residual ``r = [z_p - ẑ_p, Log(z_q ⊗ ẑ_q⁻¹)]`` (6,), the
rotation part expressed in V.

Deviation from the design notes (``lambda * (R_VW p_WC + p_VW)``, p_VW metric): here p_VW is the
VO-frame position of the W origin *in VO units*, outside the scale. The VO's origin is arbitrary;
with p_VW inside the product, dz_p/ds = z_p scales about that arbitrary origin and a scale error
produces a position jump proportional to |z_p|. With p_VW outside, dz_p/ds = lambda R_VW p_WC
scales about the W origin (the filter's start), which keeps s and p decoupled at the start.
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
    """One VO camera pose ``T_VC``.

    ``p_VC`` (3,) in VO units, ``q_VC`` [w, x, y, z], ``R`` optional 6x6 covariance of the
    residual (position in VO units^2 first, then rotation in rad^2, rotation expressed in V),
    ``map_id`` changes when the VO re-initialises (a new V frame).
    """

    t_ns: int
    p_VC: Array
    q_VC: Array
    R: Array | None = None
    map_id: int = 0


def predict(x: NominalState) -> tuple[Array, Array]:
    """Predicted measurement ``(ẑ_p (3,) [VO units], ẑ_q (4,))`` of the nominal state."""
    R_VW = quat_to_rot(x.q_VW)
    p_WC = x.p_WI + quat_to_rot(x.q_WI) @ x.p_IC
    z_p = x.scale * (R_VW @ p_WC) + x.p_VW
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
    Rp_WC = lam * (R_VW @ p_WC)
    H = np.zeros((6, st.N_ERR))
    H[0:3, st.P] = lam * R_VW  # dr_p/ddp
    H[0:3, st.TH] = -lam * R_VW @ skew(Rp_IC)  # dr_p/ddth
    H[0:3, st.S] = Rp_WC  # dr_p/dds
    H[0:3, st.TH_VW] = -lam * R_VW @ skew(p_WC)  # dr_p/ddth_VW (right perturbation, W)
    H[0:3, st.P_VW] = np.eye(3)  # dr_p/ddp_VW (VO units)
    H[0:3, st.P_IC] = lam * R_VW @ R_WI  # dr_p/ddp_IC
    H[3:6, st.TH] = R_VW  # dr_th/ddth
    H[3:6, st.TH_VW] = R_VW  # dr_th/ddth_VW
    H[3:6, st.TH_IC] = R_VW @ R_WI @ R_IC  # dr_th/ddth_IC (local)
    return H


# ---------------------------------------------------------------------- relative pose updates
def relative_measurement(z_prev: PoseMeasurement, z: PoseMeasurement) -> tuple[Array, Array]:
    """VO motion between two poses in the earlier camera frame C': ``(dp (3,) [VO units],
    dq (4,))`` with ``dp = R_VC'^T (p_VC - p_VC')`` and ``dq = q_VC'^-1 ⊗ q_VC``."""
    R_prev = quat_to_rot(z_prev.q_VC)
    return R_prev.T @ (z.p_VC - z_prev.p_VC), quat_multiply(_conj(z_prev.q_VC), z.q_VC)


def _conj(q: Array) -> Array:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def predict_relative(x: NominalState) -> tuple[Array, Array]:
    """Predicted camera motion from the clone (previous VO pose) to now, in the clone's camera
    frame: ``lambda R_IC^T R_c^T (p_WC - p_WC')`` and ``q_IC^-1 ⊗ q_c^-1 ⊗ q_WI ⊗ q_IC``."""
    R_IC = quat_to_rot(x.q_IC)
    R_c = quat_to_rot(x.q_clone)
    d = x.p_WI + quat_to_rot(x.q_WI) @ x.p_IC - x.p_clone - R_c @ x.p_IC
    dp = x.scale * (R_IC.T @ (R_c.T @ d))
    dq = quat_multiply(quat_multiply(_conj(x.q_IC), _conj(x.q_clone)),
                       quat_multiply(x.q_WI, x.q_IC))
    return dp, dq


def relative_residual(x: NominalState, dp: Array, dq: Array) -> Array:
    """Residual (6,) of a measured relative motion; rotation part in the clone's camera frame."""
    dp_hat, dq_hat = predict_relative(x)
    return np.concatenate([dp - dp_hat, small_angle_error(dq, dq_hat)])


def relative_jacobian(x: NominalState) -> Array:
    """Jacobian H (6 x N_ERR) of the relative prediction (q_IC, p_IC treated as fixed)."""
    lam = x.scale
    R_IC = quat_to_rot(x.q_IC)
    R_c = quat_to_rot(x.q_clone)
    R_WI = quat_to_rot(x.q_WI)
    Rp = R_WI @ x.p_IC
    Rcp = R_c @ x.p_IC
    d = x.p_WI + Rp - x.p_clone - Rcp
    A = R_IC.T @ R_c.T  # W -> clone camera frame
    H = np.zeros((6, st.N_ERR))
    H[0:3, st.P] = lam * A  # dr_p/ddp
    H[0:3, st.TH] = -lam * A @ skew(Rp)  # dr_p/ddth
    H[0:3, st.S] = lam * (A @ d)  # dr_p/dds
    H[0:3, st.CL_P] = -lam * A  # dr_p/ddp_c
    H[0:3, st.CL_TH] = lam * A @ (skew(d) + skew(Rcp))  # dr_p/ddth_c
    H[3:6, st.TH] = A  # dr_th/ddth
    H[3:6, st.CL_TH] = -A  # dr_th/ddth_c
    return H
