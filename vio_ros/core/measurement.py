"""
The VO pose measurement model: camera pose in the VO frame V, position in VO units.

``z_p = lambda * R_VW (p_WC - p_pivot) + p_VW + e_vo`` with ``p_WC = p_WI + R_WI p_IC`` (``e_vo``
the VO's correlated position error when modelled, else 0), and
``z_q = Exp(e_th) ⊗ q_VW ⊗ q_WI ⊗ q_IC`` (``e_th`` the VO's correlated orientation error in V
when modelled, else 0). Residual ``r = [z_p - ẑ_p, Log(z_q ⊗ ẑ_q⁻¹)]`` (6,), the
rotation part expressed in V. With the VO's clock offset td estimated, the body pose is the one
td after the stamp, to first order (``p_WI + v_WI td``, ``q_WI ⊗ Exp(w td)``); the position's
share of it may be weighted by ``f`` in [0, 1] (``p_WI + f v_WI td``: the filter phases td into
the position model as it learns it, see ``Eskf.td_position_weight``).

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
    quat_exp,
    quat_multiply,
    quat_to_rot,
    skew,
    small_angle_error,
    so3_left_jacobian,
    so3_log,
)
from vio_ros.core.state import Clone, NominalState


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


def camera_at_pose_time(x: NominalState, w_I: Array | None = None,
                        f: float = 1.0) -> tuple[Array, Array, Array]:
    """
    Return the camera's pose in W when the pose was taken: ``(p_WC (3,) [m], R_WI, q_WI)``.

    A pose stamped t shows the camera at t + ``x.td`` (the VO's clock offset, estimated with
    ``filter.estimate_time_offset``): the body moved on by v td and turned by Exp(w td) meanwhile
    (first order; ``w_I`` (3,) is the body's bias-free angular rate [rad/s], None: not turning).
    With td = 0 this is the state's own camera pose. ``R_WI`` (3x3) and ``q_WI`` (4,) are the
    body's rotation then; ``w_I``'s own bias error times td is left out (second order). ``f``:
    the weight of td in the position (1: all of it; the rotation always takes all of it).
    """
    R_WI, q_WI = quat_to_rot(x.q_WI), x.q_WI
    p_WI = x.p_WI
    if x.td != 0.0:
        p_WI = p_WI + x.v_WI * (f * x.td)
        if w_I is not None:
            q_WI = quat_multiply(q_WI, quat_exp(np.asarray(w_I, dtype=np.float64) * x.td))
            R_WI = quat_to_rot(q_WI)
    return p_WI + R_WI @ x.p_IC, R_WI, q_WI


def predict(x: NominalState, w_I: Array | None = None, f: float = 1.0) -> tuple[Array, Array]:
    """
    Predicted measurement ``(ẑ_p (3,) [VO units], ẑ_q (4,))`` of the nominal state.

    ``w_I``: the body's bias-free angular rate [rad/s] (only used with a clock offset x.td);
    ``f``: td's weight in the position (:func:`camera_at_pose_time`).
    """
    R_VW = quat_to_rot(x.q_VW)
    p_WC, _, q_WI = camera_at_pose_time(x, w_I, f)
    z_p = x.scale * (R_VW @ (p_WC - x.p_pivot)) + x.p_VW + x.e_vo
    z_q = quat_multiply(quat_multiply(x.q_VW, q_WI), x.q_IC)
    if x.e_th.any():
        z_q = quat_multiply(quat_exp(x.e_th), z_q)
    return z_p, z_q


def residual(x: NominalState, z: PoseMeasurement, w_I: Array | None = None,
             f: float = 1.0) -> Array:
    """Residual (6,) of ``z`` against the nominal state ``x`` (``w_I``, ``f``: as in predict)."""
    z_p, z_q = predict(x, w_I, f)
    return np.concatenate([z.p_VC - z_p, small_angle_error(z.q_VC, z_q)])


def jacobian(x: NominalState, w_I: Array | None = None, f: float = 1.0) -> Array:
    """
    Jacobian H (6 x N_ERR) of the residual's prediction w.r.t. the error state (global errors).

    With the clock offset td (``w_I`` as in :func:`predict`): the position moves with the
    camera's velocity ``v_WC = v_WI + R_WI (w x p_IC)`` and the rotation with the body's rate,
    so dh_p/dtd = lambda R_VW v_WC, dh_th/dtd = R_VW R_WI w, and dh_p/ddv gains lambda R_VW td;
    the velocity's terms times ``f``, td's weight in the position (:func:`camera_at_pose_time`).
    """
    lam = x.scale
    R_VW = quat_to_rot(x.q_VW)
    p_WC, R_WI, _ = camera_at_pose_time(x, w_I, f)
    R_IC = quat_to_rot(x.q_IC)
    Rp_IC = R_WI @ x.p_IC
    d = p_WC - x.p_pivot
    Rp_WC = lam * (R_VW @ d)
    H = np.zeros((6, st.N_ERR))
    H[0:3, st.P] = lam * R_VW  # dr_p/ddp
    H[0:3, st.TH] = -lam * R_VW @ skew(Rp_IC)  # dr_p/ddth
    H[0:3, st.S] = Rp_WC  # dr_p/dds
    H[0:3, st.TH_VW] = -lam * R_VW @ skew(d)  # dr_p/ddth_VW (right perturbation, W)
    H[0:3, st.P_VW] = np.eye(3)  # dr_p/ddp_VW (VO units)
    H[0:3, st.E_VO] = np.eye(3)  # dr_p/dde_vo (VO units)
    H[0:3, st.P_IC] = lam * R_VW @ R_WI  # dr_p/ddp_IC
    H[3:6, st.TH] = R_VW  # dr_th/ddth
    H[3:6, st.TH_VW] = R_VW  # dr_th/ddth_VW
    H[3:6, st.TH_IC] = R_VW @ R_WI @ R_IC  # dr_th/ddth_IC (local)
    w = np.zeros(3) if w_I is None else np.asarray(w_I, dtype=np.float64)
    H[0:3, st.V] = (lam * f * x.td) * R_VW  # dr_p/ddv (the motion over td)
    H[0:3, st.TD] = lam * (R_VW @ (f * x.v_WI + R_WI @ np.cross(w, x.p_IC)))  # dr_p/ddtd
    H[3:6, st.TD] = R_VW @ (R_WI @ w)  # dr_th/ddtd
    if x.e_th.any():  # the orientation error turns every rotation row: Exp(e) Exp(d) q
        H[3:6, :] = quat_to_rot(quat_exp(x.e_th)) @ H[3:6, :]
        H[3:6, st.E_TH] = so3_left_jacobian(x.e_th)  # dr_th/dde_th: Exp(e + d) = Exp(J_l d) Exp(e)
    else:
        H[3:6, st.E_TH] = np.eye(3)  # (J_l(0) = I)
    return H


# ---------------------------------------------------------------------- relative (increments)
# With ``filter.vo_relative`` the filter measures the VO's motion between two poses instead of
# each pose in V: the state at the previous pose is cloned (its p_WI and attitude, stochastic
# cloning) and the increment
#   z_p = R_VC'^T (p_VC - p_VC')          [VO units, in the previous camera frame]
#   z_R = R_VC'^T R_VC
# is predicted as h_p = lambda (R_WC'^T (p_WC - p_WC') + b_vo dt), h_R = R_WC'^T R_WC (b_vo: the
# VO's velocity error, correlated over about a second, when modelled; dt the increment's
# span). The VO's frame (q_VW, p_VW) drops out, and so does every error the VO accumulated
# before the previous pose: what the filter sees is the VO's error over one increment, not its
# drift.


def _increment_geometry(x: NominalState, c: Clone) -> tuple[Array, Array, Array, Array, Array]:
    """
    Return the camera poses at the clone and now: R_WC, R_WC' (3x3), R_WI p_IC, R_WI' p_IC, d.

    ``d = p_WC - p_WC'`` [m], the camera's displacement in W.
    """
    R_IC = quat_to_rot(x.q_IC)
    R_WI, R_WIc = quat_to_rot(x.q_WI), quat_to_rot(c.q_WI)
    a, a_c = R_WI @ x.p_IC, R_WIc @ x.p_IC
    return R_WI @ R_IC, R_WIc @ R_IC, a, a_c, (x.p_WI + a) - (c.p_WI + a_c)


def relative_residual(x: NominalState, c: Clone, z: PoseMeasurement) -> Array:
    """Residual (6,) of the increment from clone ``c`` to ``z``: [z_p - h_p, Log(h_R^T z_R)]."""
    R_WC, R_WCc, _, _, d = _increment_geometry(x, c)
    h_p = x.scale * (R_WCc.T @ d + x.b_vo * ((z.t_ns - c.t_ns) * 1e-9))
    R_VCc = quat_to_rot(c.q_VC)
    z_p = R_VCc.T @ (z.p_VC - c.p_VC)
    z_R = R_VCc.T @ quat_to_rot(z.q_VC)
    h_R = R_WCc.T @ R_WC
    return np.concatenate([z_p - h_p, so3_log(h_R.T @ z_R)])


def relative_jacobian(x: NominalState, c: Clone, t_ns: int) -> tuple[Array, Array]:
    """
    Jacobians of the increment's prediction: (6 x N_ERR) on the state, (6 x 6) on the clone.

    ``t_ns``: the stamp of the increment's second pose. The clone's error is [dp (3) [m], dth
    (3) [rad], global like the state's]; the rotation residual is expressed in the current
    camera frame. The VO's velocity error ``b_vo`` adds ``lambda b_vo dt`` to the translation.
    """
    lam = x.scale
    R_WC, R_WCc, a, a_c, d = _increment_geometry(x, c)
    H = np.zeros((6, st.N_ERR))
    H[0:3, st.P] = lam * R_WCc.T
    H[0:3, st.TH] = -lam * R_WCc.T @ skew(a)
    dt = (t_ns - c.t_ns) * 1e-9
    H[0:3, st.S] = lam * (R_WCc.T @ d + x.b_vo * dt)
    H[0:3, st.B_VO] = lam * dt * np.eye(3)
    H[3:6, st.TH] = R_WC.T
    Hc = np.zeros((6, 6))
    Hc[0:3, 0:3] = -lam * R_WCc.T
    Hc[0:3, 3:6] = lam * R_WCc.T @ (skew(d) + skew(a_c))
    Hc[3:6, 3:6] = -R_WC.T
    return H, Hc
