"""
Nominal state and error-state layout of the ESKF.

Error state (39): dp, dv, dth (global, in W), dba, dbg, ds, dth_VW, dp_VW, dth_IC (local), dp_IC,
dm, db_vo, dtd, de_vo, de_th.

``s`` is the log of the VO's unit now (what a pose measures); ``m`` the slowly varying mean it
wanders about (first-order Gauss-Markov: s - m decays with a time constant), estimated only when
the unit-wander model is on. ``b_vo`` is the VO's velocity error in the camera frame of an
increment's first pose (first-order Gauss-Markov), estimated only with relative updates and
``vo_increment_bias_sigma`` > 0. ``td`` is the VO's clock offset the filter estimates (a pose
stamped t shows the camera at IMU time t + td), only with ``estimate_time_offset``. ``e_vo`` is
the VO's position error in V (VO units), correlated over seconds (first-order Gauss-Markov): a
pose measures the camera's position plus it; estimated only with absolute pose updates and
``vo_error_sigma`` > 0. ``e_th`` is the VO's orientation error (a rotation vector in V, left:
a pose's orientation is ``Exp(e_th) ⊗`` the camera's), correlated over seconds (first-order
Gauss-Markov), estimated only with absolute pose updates and ``vo_rotation_error_sigma`` > 0:
unlike a tilt of q_VW it leaves the positions alone.

``dth_VW`` is a right perturbation expressed in W: ``q_VW = q_VW_hat ⊗ Exp(dth_VW)``, so its third
component is the (unobservable) yaw of the vision frame about gravity and can be fixed on its own,
while roll/pitch (gravity direction in V) stay estimable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vio_ros.core.geometry import Array, quat_exp, quat_multiply, quat_normalize, quat_to_rot

P = slice(0, 3)  # position p_WI [m]
V = slice(3, 6)  # velocity v_WI [m/s]
TH = slice(6, 9)  # attitude error of q_WI (global, W) [rad]
BA = slice(9, 12)  # accelerometer bias [m/s^2]
BG = slice(12, 15)  # gyroscope bias [rad/s]
S = 15  # s = ln(lambda) [-]
TH_VW = slice(16, 19)  # attitude error of q_VW (right, W) [rad]
P_VW = slice(19, 22)  # p_VW [VO units]
TH_IC = slice(22, 25)  # attitude error of q_IC (local, C) [rad]
P_IC = slice(25, 28)  # p_IC [m]
M = 28  # m: the mean of s the VO's unit wanders about [-]
B_VO = slice(29, 32)  # b_vo: the VO's velocity error over an increment (camera frame) [m/s]
TD = 32  # td: a VO pose stamped t shows the camera at IMU time t + td [s]
E_VO = slice(33, 36)  # e_vo: the VO's correlated position error in V [VO units]
E_TH = slice(36, 39)  # e_th: the VO's correlated orientation error in V (left) [rad]
N_ERR = 39
N_CLONE = 6  # the clone's error [dp, dth] after the active dims in P (relative updates)


@dataclass(frozen=True)
class Clone:
    """
    The state at the previous VO pose and that pose (``filter.vo_relative``; never mutated).

    ``p_WI`` (3,) [m] and ``q_WI`` of the IMU then; ``p_VC`` (3,) [VO units] and ``q_VC`` of the
    VO's camera pose then. Its error [dp, dth] (global, like the state's) sits after the active
    error states in P.
    """

    p_WI: Array
    q_WI: Array
    p_VC: Array
    q_VC: Array
    t_ns: int = 0  # the pose's stamp [ns]

    def injected(self, dx: Array) -> Clone:
        """Return the clone corrected by ``dx`` (6,): [dp (3) m, dth (3) rad]."""
        return Clone(self.p_WI + dx[0:3],
                     quat_normalize(quat_multiply(quat_exp(dx[3:6]), self.q_WI)),
                     self.p_VC, self.q_VC, self.t_ns)


@dataclass
class NominalState:
    """Nominal ESKF state. Quaternions Hamilton [w, x, y, z]; all vectors shape (3,)."""

    p_WI: Array = field(default_factory=lambda: np.zeros(3))  # IMU position in W [m]
    v_WI: Array = field(default_factory=lambda: np.zeros(3))  # IMU velocity in W [m/s]
    q_WI: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))  # IMU in W
    b_a: Array = field(default_factory=lambda: np.zeros(3))  # accelerometer bias [m/s^2]
    b_g: Array = field(default_factory=lambda: np.zeros(3))  # gyroscope bias [rad/s]
    s: float = 0.0  # ln(lambda), lambda = VO units per metre
    q_VW: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))  # W in V
    p_VW: Array = field(default_factory=lambda: np.zeros(3))  # W origin in V [VO units]
    q_IC: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))  # camera in I
    p_IC: Array = field(default_factory=lambda: np.zeros(3))  # camera position in I [m]
    p_pivot: Array = field(default_factory=lambda: np.zeros(3))  # W point the scale pivots
    # about (a constant of the measurement model, not estimated) [m]
    m: float = 0.0  # the mean ln(lambda) the unit wanders about (Gauss-Markov model) [-]
    clone: Clone | None = None  # the state at the previous VO pose (relative updates only)
    b_vo: Array = field(default_factory=lambda: np.zeros(3))  # VO velocity error, camera [m/s]
    td: float = 0.0  # the VO's clock offset: a pose stamped t is the camera at t + td [s]
    e_vo: Array = field(default_factory=lambda: np.zeros(3))  # VO position error, V [VO units]
    e_th: Array = field(default_factory=lambda: np.zeros(3))  # VO orientation error, V [rad]

    @property
    def scale(self) -> float:
        """Return lambda = exp(s) [VO units per metre]."""
        return float(np.exp(self.s))

    def copy(self) -> NominalState:
        """Deep copy."""
        return NominalState(self.p_WI.copy(), self.v_WI.copy(), self.q_WI.copy(),
                            self.b_a.copy(), self.b_g.copy(), self.s, self.q_VW.copy(),
                            self.p_VW.copy(), self.q_IC.copy(), self.p_IC.copy(),
                            self.p_pivot.copy(), self.m, self.clone, self.b_vo.copy(),
                            self.td, self.e_vo.copy(), self.e_th.copy())

    def inject(self, dx: Array) -> None:
        """Apply an error-state correction ``dx`` (N_ERR,) to the nominal state in place."""
        self.p_WI = self.p_WI + dx[P]
        self.v_WI = self.v_WI + dx[V]
        self.q_WI = quat_normalize(quat_multiply(quat_exp(dx[TH]), self.q_WI))
        self.b_a = self.b_a + dx[BA]
        self.b_g = self.b_g + dx[BG]
        self.s = self.s + float(dx[S])
        self.q_VW = quat_normalize(quat_multiply(self.q_VW, quat_exp(dx[TH_VW])))
        self.p_VW = self.p_VW + dx[P_VW]
        self.q_IC = quat_normalize(quat_multiply(self.q_IC, quat_exp(dx[TH_IC])))
        self.p_IC = self.p_IC + dx[P_IC]
        self.m = self.m + float(dx[M])
        self.b_vo = self.b_vo + dx[B_VO]
        self.td = self.td + float(dx[TD])
        self.e_vo = self.e_vo + dx[E_VO]
        self.e_th = self.e_th + dx[E_TH]

    @property
    def R_WI(self) -> Array:
        """Rotation matrix of q_WI (3x3)."""
        return quat_to_rot(self.q_WI)
