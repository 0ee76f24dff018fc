"""
Error-state Kalman filter: IMU propagation, VO pose updates, delayed updates, re-anchoring.

The filter knows no ROS and no files. Time is integer nanoseconds. The covariance ``P`` is kept
over the *active* error dimensions only (fixed states such as the vision-frame yaw have exactly
zero variance and are never corrected); :attr:`Eskf.active` maps them into the N_ERR layout of
:mod:`vio_ros.core.state`.

The VO's unit: ``s = ln(lambda)`` is what a pose measures now. By default it is a random walk.
With ``scale_wander_sigma`` > 0 it is the sum of a slow mean ``m`` (random walk) and a
first-order Gauss-Markov wander ``s - m`` (stationary std ``scale_wander_sigma``, correlation
time ``scale_wander_tau_s``): a monocular VO's unit drifts slowly and back, which white noise on
the poses does not describe, and lambda's std must cover it.

Relative updates (``vo_relative``): the state at each pose is cloned (p_WI and the attitude: six
rows after the active ones in ``P``, and ``NominalState.clone``, so the snapshots of delayed
updates carry them) and the next pose is applied as the VO's increment from it
(:func:`measurement.relative_residual`). Optionally with a Gauss-Markov VO velocity error
(``b_vo``) and the poses themselves applied with lambda held (a Schmidt update).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import numpy as np
from scipy.stats import chi2

from vio_ros.core import measurement
from vio_ros.core import state as st
from vio_ros.core.geometry import (
    Array,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_rot,
    skew,
)
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import MAX_ACCEL_M_S2, MAX_GYRO_RAD_S, FilterOptions, ImuNoise
from vio_ros.core.state import Clone, NominalState

NS = 1e-9  # seconds per nanosecond: the one place int ns become float seconds in the filter


def _rot(w: float, x: float, y: float, z: float) -> list[float]:
    """Row-major rotation matrix (9 floats) of a unit quaternion (same as quat_to_rot)."""
    return [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]


def _block_idx(r0: int, c0: int, diag_only: bool = False) -> list[int]:
    if diag_only:
        return [(r0 + i) * 15 + c0 + i for i in range(3)]
    return [(r0 + i) * 15 + c0 + j for i in range(3) for j in range(3)]


_T = TypeVar("_T")

# flat indices into the 15x15 F buffer, in the order _integrate writes the values
_F_IDX = np.array(_block_idx(0, 3, True) + _block_idx(3, 6) + _block_idx(3, 9)
                  + _block_idx(6, 12) + _block_idx(0, 6) + _block_idx(0, 9))


IMU_NON_FINITE = "NaN or Inf value"  # ImuSample.problem's text for a value not finite


class ImuSample(NamedTuple):
    """
    One IMU sample.

    Stamp [ns], angular rate (3,) [rad/s] and specific force (3,) [m/s^2], both in the IMU frame I.
    """

    t_ns: int
    w: Array
    a: Array

    def problem(self, max_gyro_rad_s: float = MAX_GYRO_RAD_S,
                max_accel_m_s2: float = MAX_ACCEL_M_S2) -> str | None:
        """
        Say what makes this sample unusable (non-finite, or beyond an IMU's range), else None.

        A rate or specific force beyond the bounds (any axis) is a sensor, driver or file fault,
        not motion: integrated, it would poison the attitude and the covariance for good.
        """
        # Python floats: this runs for every sample the pipeline takes (numpy calls on
        # 3-vectors cost more than the arithmetic)
        w = [abs(float(v)) for v in np.ravel(self.w)]
        a = [abs(float(v)) for v in np.ravel(self.a)]
        if not all(map(math.isfinite, w + a)):
            return IMU_NON_FINITE
        if max(w) > max_gyro_rad_s:
            return (f"angular rate {max(w):.4g} rad/s beyond {max_gyro_rad_s:g} rad/s (no IMU "
                    "measures that: a fault)")
        if max(a) > max_accel_m_s2:
            return (f"specific force {max(a):.4g} m/s^2 beyond {max_accel_m_s2:g} m/s^2 (no IMU "
                    "measures that: a fault)")
        return None


@dataclass
class UpdateResult:
    """Diagnostics of one VO update: innovation r (6,), its covariance S (6x6), NIS, outcome."""

    t_ns: int
    r: Array
    S: Array
    nis: float
    accepted: bool
    reason: str = ""  # "" when accepted, else "gated", "too_old", "future", "not_initialized"
    R: Array | None = None  # the measurement noise used (6x6; S - R = H P H^T), when updated


def _restart_dims(P: Array, rows: Array | list[int] | int, var: Array | float) -> None:
    """Give P's ``rows`` (and columns) the variances ``var``, uncorrelated with the rest."""
    P[rows, :] = 0.0
    P[:, rows] = 0.0
    P[rows, rows] = var


def _rows_in(active: list[int], dims: slice) -> Array:
    """Return the rows of P (int array) that hold the error dims ``dims`` (the active ones)."""
    return np.array([i for i, d in enumerate(active) if dims.start <= d < dims.stop], dtype=int)


def _decay(P: Array, rows: Array, phi: float) -> None:
    """Scale the ``rows`` of P and their columns by ``phi`` in place (a Gauss-Markov step)."""
    P[rows, :] *= phi
    P[:, rows] *= phi


class FilterError(RuntimeError):
    """The filter was used out of order (e.g. an IMU stamp going back)."""


def interpolate_imu(s0: ImuSample, s1: ImuSample, t_ns: int) -> ImuSample:
    """Linear interpolation of two IMU samples at ``t_ns`` (s0.t_ns <= t_ns <= s1.t_ns)."""
    span = s1.t_ns - s0.t_ns
    alpha = 0.0 if span <= 0 else (t_ns - s0.t_ns) / span
    return ImuSample(t_ns, s0.w + alpha * (s1.w - s0.w), s0.a + alpha * (s1.a - s0.a))


class Eskf:
    """
    Loosely coupled IMU + VO-pose ESKF with metric scale ``s = ln(lambda)``.

    Use :meth:`initialize`, then :meth:`propagate` for every IMU sample in time order and
    :meth:`update_pose` for VO poses (at or before the latest IMU stamp; older ones are applied at
    their stamp from the state buffer and the newer IMU samples are re-propagated).
    """

    def __init__(self, options: FilterOptions, noise: ImuNoise) -> None:
        options.validate()
        noise.validate()
        self.options = options
        self.noise = noise
        self.g_W = np.array([0.0, 0.0, -options.gravity])
        self._g = (0.0, 0.0, -options.gravity)
        self._F = np.eye(15)
        self._q_last: Array | None = None  # q_WI object whose rotation is cached in _R_last
        self._R_last: list[float] = []
        k = options.imu_noise_inflation
        self._q_a = (k * noise.accel_noise_density) ** 2
        self._q_g = (k * noise.gyro_noise_density) ** 2
        self._q_ba = (k * noise.accel_random_walk) ** 2
        self._q_bg = (k * noise.gyro_random_walk) ** 2
        self._q_s = options.scale_random_walk**2
        self._q_vw = options.vision_rollpitch_random_walk**2
        active = list(range(16))
        self._rel = options.vo_relative  # increments
        # ... and the poses too, lambda held (else the vision frame is not measured)
        self._hyb = self._rel and options.vo_relative_with_poses
        frame = not self._rel or self._hyb
        if options.estimate_vision_rollpitch and frame:
            active += [st.TH_VW.start, st.TH_VW.start + 1]
        if options.estimate_vision_yaw and frame:
            active += [st.TH_VW.start + 2]
        if options.estimate_vision_position and frame:
            active += list(range(st.P_VW.start, st.P_VW.stop))
        if options.estimate_cam_rotation:
            active += list(range(st.TH_IC.start, st.TH_IC.stop))
        if options.estimate_cam_position:
            active += list(range(st.P_IC.start, st.P_IC.stop))
        self._wander = options.scale_wander_sigma > 0.0
        if self._wander:
            active += [st.M]
        self._vo_bias = self._rel and options.vo_increment_bias_sigma > 0.0
        if self._vo_bias:
            active += list(range(st.B_VO.start, st.B_VO.stop))
        self._vo_err = not self._rel and options.vo_error_sigma > 0.0  # poses only
        self._repivot_on = (options.repivot and not self._rel
                            and options.estimate_vision_position)
        if self._vo_err:
            active += list(range(st.E_VO.start, st.E_VO.stop))
        self._vo_rot_err = not self._rel and options.vo_rotation_error_sigma > 0.0  # poses only
        if self._vo_rot_err:
            active += list(range(st.E_TH.start, st.E_TH.stop))
        self._td = options.estimate_time_offset and not self._rel  # poses only
        if self._td:
            active += [st.TD]
        self.active = np.array(active, dtype=int)  # active error dims in the N_ERR layout
        self._im = active.index(st.M) if self._wander else -1  # row of m in P
        self._itd = active.index(st.TD) if self._td else -1  # row of td in P
        self._tau = options.scale_wander_tau_s
        n = len(active)
        self._qdiag = np.zeros(n)  # continuous noise density per active dim [unit^2/s]
        self._qdiag[3:6] = self._q_a
        self._qdiag[6:9] = self._q_g
        self._qdiag[9:12] = self._q_ba
        self._qdiag[12:15] = self._q_bg
        self._qdiag[15] = self._q_s
        if self._wander:  # s - m is Gauss-Markov: driving density 2 sigma^2 / tau; m walks
            self._qdiag[15] = 2.0 * options.scale_wander_sigma**2 / self._tau
            self._qdiag[self._im] = self._q_s
        for i, dim in enumerate(active):
            if st.TH_VW.start <= dim < st.TH_VW.start + 2:
                self._qdiag[i] = self._q_vw
            elif dim == st.TH_VW.start + 2:
                self._qdiag[i] = options.vision_yaw_random_walk**2
            elif st.P_VW.start <= dim < st.P_VW.stop:
                self._qdiag[i] = options.vision_position_random_walk**2  # x lambda^2 below
            elif dim == st.TD:
                self._qdiag[i] = options.time_offset_random_walk**2
        self._pvw_rows = [i for i, d in enumerate(active) if st.P_VW.start <= d < st.P_VW.stop]
        # b_vo, e_vo, e_th: first-order Gauss-Markov, driving density 2 sigma^2 / tau (e_vo's
        # in VO units: x lambda^2 in _refresh_noise)
        self._bvo_rows = _rows_in(active, st.B_VO)
        self._evo_rows = _rows_in(active, st.E_VO)
        self._eth_rows = _rows_in(active, st.E_TH)
        markov = (("e_vo", self._evo_rows, options.vo_error_sigma, options.vo_error_tau_s),
                  ("e_th", self._eth_rows, options.vo_rotation_error_sigma,
                   options.vo_rotation_error_tau_s),
                  ("b_vo", self._bvo_rows, options.vo_increment_bias_sigma,
                   options.vo_increment_bias_tau_s))
        self._markov = [(name, rows, tau) for name, rows, _, tau in markov if len(rows)]
        for _, rows, sigma, tau in markov:
            self._qdiag[rows] = 2.0 * sigma**2 / tau
        self._n = n  # active error dims; with relative updates the clone's 6 follow in P
        # td is learned from the orientation only: the position's dependence on it (p + v td)
        # stays in the model, hence in S and in every other state's gain, but the position
        # residual does not move td itself (a consider-style gain; the Joseph form keeps P
        # right for it). A VO's position drift runs with its velocity and pulls td: KITTI 00's
        # S-PTAM poses, stamped 113 ms early, gave td creeping to 74 ms over 150 s with it.
        # While lambda is still far from known (s's std above time_offset_hold_scale_sigma),
        # td is not updated at all: the attitude's transient after the start is taken for a
        # clock offset otherwise (EuRoC V1_02 from lambda0 0.7x: td -50 +- 20 ms, then back)
        self._pose_gain_mask: Array | None = None
        self._pose_gain_hold: Array | None = None
        if self._td:
            self._pose_gain_mask = np.ones((n, 6))
            self._pose_gain_mask[self._itd, 0:3] = 0.0
            self._pose_gain_hold = self._pose_gain_mask.copy()
            self._pose_gain_hold[self._itd, :] = 0.0
        if self._rel:
            self._qdiag = np.concatenate([self._qdiag, np.zeros(st.N_CLONE)])  # constant
            n += st.N_CLONE
        self._qdiag_eff = self._qdiag.copy()  # with p_VW's density scaled by lambda^2
        self._gate = (float(chi2.ppf(options.nis_gate_probability, 6))
                      if options.nis_gate_probability > 0.0 else math.inf)
        self.x = NominalState()
        self.P = np.zeros((n, n))
        self.t_ns: int | None = None
        self._last: ImuSample | None = None
        self._imu_buffer: deque[ImuSample] = deque()
        self._snapshots: deque[tuple[int, NominalState, Array, ImuSample]] = deque()
        self._since_snapshot = 0
        self.snapshot_every = 20  # IMU samples between buffered states
        self.consecutive_rejections = 0
        self._ungate_next = False  # relative updates: the next increment is taken ungated
        self.last_pose_ns: int | None = None  # stamp of the newest VO pose used or anchored
        # (stamp, state, sigmas) right after the latest update, before any re-propagation
        self.state_at_update: tuple[int, NominalState, Array] | None = None
        self.updates = 0
        self.rejected = 0

    # ------------------------------------------------------------------ set-up
    @property
    def initialized(self) -> bool:
        """Tell whether :meth:`initialize` was called."""
        return self.t_ns is not None

    def initialize(self, sample: ImuSample, x: NominalState, sigmas: Array,
                   velocity_from_vo: bool = False) -> None:
        """
        Start at ``sample.t_ns`` with nominal state ``x`` and std devs ``sigmas`` (N_ERR,).

        Entries for inactive (fixed) dims are ignored. ``velocity_from_vo``: ``x.v_WI`` was
        measured in VO units and divided by lambda0 (v = v_VO / lambda), so dv = -v ds: the
        filter starts with that correlation (without it, it blames a wrong lambda0 on v).
        """
        self.x = x.copy()
        self.x.clone = None
        self.P = np.diag(np.asarray(sigmas, dtype=np.float64)[self.active] ** 2)
        if self._rel:  # no clone yet (the first pose makes it)
            self.P = np.pad(self.P, (0, st.N_CLONE))
        if velocity_from_vo:
            v0, var_s = self.x.v_WI, self.P[st.S, st.S]
            self.P[3:6, 3:6] += np.outer(v0, v0) * var_s
            self.P[3:6, st.S] = -v0 * var_s
            self.P[st.S, 3:6] = -v0 * var_s
        if self._wander:
            self._start_mean()
        self.last_pose_ns = None
        self.t_ns = sample.t_ns
        self._last = sample
        self.restart_history()
        self._refresh_noise()

    def _start_mean(self) -> None:
        """
        Start the wander model from s: m = s, as uncertain as s was, plus the wander's std on s.

        s = m + w with w ~ N(0, sigma_w^2) independent of m: P_mm = P_ms = P_ss(before) and
        P_ss = P_ss(before) + sigma_w^2; m's other correlations are s's.
        """
        im = self._im
        self.x.m = self.x.s
        self.P[im, :] = self.P[st.S, :]
        self.P[:, im] = self.P[:, st.S]
        self.P[im, im] = self.P[st.S, st.S]
        self.P[st.S, st.S] += self.options.scale_wander_sigma**2

    def restart_history(self) -> None:
        """
        Make the current state and covariance the only snapshot for delayed updates.

        Call it after changing x or P outside propagate/update (initial correlations, anchoring):
        a delayed update rewinds to a snapshot, and an older one would undo the change.
        """
        assert self.t_ns is not None and self._last is not None
        self._imu_buffer.clear()
        self._snapshots = deque([(self.t_ns, self.x.copy(), self.P.copy(), self._last)])
        self._since_snapshot = 0

    def _refresh_noise(self) -> None:
        """
        Scale the p_VW random walk to VO units.

        p_VW walks in VO units: its metric density times lambda^2 (lambda changes slowly, so
        this is refreshed after each update rather than every IMU sample).
        """
        self._qdiag_eff = self._qdiag.copy()
        if self._pvw_rows:
            self._qdiag_eff[self._pvw_rows] *= self.x.scale**2
        if self._vo_err:
            self._qdiag_eff[self._evo_rows] *= self.x.scale**2

    def default_sigmas(self, sigma_s: float, sigma_v: float | None = None) -> Array:
        """Return initial std devs (N_ERR,) from the options, ``sigma_s`` for s = ln(lambda)."""
        o = self.options
        sig = np.zeros(st.N_ERR)
        sig[st.P] = o.sigma_p0
        sig[st.V] = o.sigma_v0 if sigma_v is None else sigma_v
        sig[st.TH] = [o.sigma_rollpitch0, o.sigma_rollpitch0, o.sigma_yaw0]
        sig[st.BA] = o.sigma_ba0
        sig[st.BG] = o.sigma_bg0
        sig[st.S] = sigma_s
        sig[st.TH_VW] = [o.sigma_vision_rollpitch0, o.sigma_vision_rollpitch0, 1e-6]
        sig[st.P_VW] = 1e-6
        sig[st.TH_IC] = o.sigma_cam_rotation0
        sig[st.P_IC] = o.sigma_cam_position0
        sig[st.B_VO] = o.vo_increment_bias_sigma  # its stationary std
        sig[st.TD] = o.sigma_time_offset0
        sig[st.E_VO] = o.vo_error_sigma  # metric: the anchor sets it in VO units
        sig[st.E_TH] = o.vo_rotation_error_sigma  # its stationary std
        return sig

    # ------------------------------------------------------------------ propagation
    def propagate(self, sample: ImuSample) -> None:
        """Integrate from the last IMU sample to ``sample`` (midpoint rule) and propagate P."""
        if self._last is None or self.t_ns is None:
            raise FilterError("propagate() before initialize()")
        if sample.t_ns <= self.t_ns:
            raise FilterError(f"IMU stamp {sample.t_ns} ns is not after {self.t_ns} ns")
        self._integrate(self._last, sample)
        self._last = sample
        self.t_ns = sample.t_ns
        self._imu_buffer.append(sample)
        self._since_snapshot += 1
        if self._since_snapshot >= self.snapshot_every:
            self._snapshots.append((sample.t_ns, self.x.copy(), self.P.copy(), sample))
            self._since_snapshot = 0
            self._trim_buffer()

    def _integrate(self, s0: ImuSample, s1: ImuSample) -> None:
        """
        One midpoint step s0 -> s1 of the nominal state and of P.

        The hot path: nominal maths on Python floats (numpy calls on 3-vectors cost more than
        the arithmetic), F written into a preallocated buffer with one indexed store.
        """
        x = self.x
        dt = (s1.t_ns - s0.t_ns) * NS
        qw, qx, qy, qz = x.q_WI.tolist()
        bgx, bgy, bgz = x.b_g.tolist()
        bax, bay, baz = x.b_a.tolist()
        w0x, w0y, w0z = s0.w.tolist()
        w1x, w1y, w1z = s1.w.tolist()
        # q1 = q0 ⊗ Exp((0.5 (w0 + w1) - b_g) dt)
        rx = (0.5 * (w0x + w1x) - bgx) * dt
        ry = (0.5 * (w0y + w1y) - bgy) * dt
        rz = (0.5 * (w0z + w1z) - bgz) * dt
        ang = math.sqrt(rx * rx + ry * ry + rz * rz)
        if ang < 1e-12:
            dw, k = 1.0, 0.5
        else:
            dw, k = math.cos(0.5 * ang), math.sin(0.5 * ang) / ang
        dx_, dy_, dz_ = k * rx, k * ry, k * rz
        nw = qw * dw - qx * dx_ - qy * dy_ - qz * dz_
        nx = qw * dx_ + qx * dw + qy * dz_ - qz * dy_
        ny = qw * dy_ - qx * dz_ + qy * dw + qz * dx_
        nz = qw * dz_ + qx * dy_ - qy * dx_ + qz * dw
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        if nw < 0.0:
            inv = -inv
        nw, nx, ny, nz = nw * inv, nx * inv, ny * inv, nz * inv
        # R0 is the previous step's R1 unless an update replaced q_WI since
        R0 = self._R_last if x.q_WI is self._q_last else _rot(qw, qx, qy, qz)
        R1 = _rot(nw, nx, ny, nz)
        a0x, a0y, a0z = s0.a.tolist()
        a1x, a1y, a1z = s1.a.tolist()
        a0x -= bax
        a0y -= bay
        a0z -= baz
        a1x -= bax
        a1y -= bay
        a1z -= baz
        # mean specific force in W: 0.5 (R0 (a0 - b_a) + R1 (a1 - b_a))
        fx = 0.5 * (R0[0] * a0x + R0[1] * a0y + R0[2] * a0z + R1[0] * a1x + R1[1] * a1y
                    + R1[2] * a1z)
        fy = 0.5 * (R0[3] * a0x + R0[4] * a0y + R0[5] * a0z + R1[3] * a1x + R1[4] * a1y
                    + R1[5] * a1z)
        fz = 0.5 * (R0[6] * a0x + R0[7] * a0y + R0[8] * a0z + R1[6] * a1x + R1[7] * a1y
                    + R1[8] * a1z)
        gx, gy, gz = self._g
        ax_, ay_, az_ = fx + gx, fy + gy, fz + gz
        px, py, pz = x.p_WI.tolist()
        vx, vy, vz = x.v_WI.tolist()
        h = 0.5 * dt * dt
        x.p_WI = np.array([px + vx * dt + h * ax_, py + vy * dt + h * ay_, pz + vz * dt + h * az_])
        x.v_WI = np.array([vx + ax_ * dt, vy + ay_ * dt, vz + az_ * dt])
        x.q_WI = np.array([nw, nx, ny, nz])
        self._q_last, self._R_last = x.q_WI, R1
        # Error-state transition (global attitude error), F = I + blocks:
        #   F[dp,dv] = I dt, F[dv,dth] = -[R a]x dt, F[dv,dba] = -R dt, F[dth,dbg] = -R dt,
        #   and the dt^2/2 terms of p: F[dp,dth] = dt/2 F[dv,dth], F[dp,dba] = dt/2 F[dv,dba].
        m = [-0.5 * (u + w) * dt for u, w in zip(R0, R1)]  # -R_mid dt, row-major
        vth = [0.0, fz * dt, -fy * dt, -fz * dt, 0.0, fx * dt, fy * dt, -fx * dt, 0.0]
        hdt = 0.5 * dt
        self._F.flat[_F_IDX] = [dt, dt, dt, *vth, *m, *m, *[hdt * v for v in vth],
                                *[hdt * v for v in m]]
        F = self._F
        P = self.P
        # P <- blockdiag(F, I) P blockdiag(F, I)^T: F on the IMU rows, then on the IMU columns
        P[:15, :] = F @ P[:15, :]
        P[:, :15] = P[:, :15] @ F.T
        if self._wander:  # s -> phi s + (1 - phi) m, m unchanged (exact for the step)
            phi = math.exp(-dt / self._tau)
            im = self._im
            x.s = phi * x.s + (1.0 - phi) * x.m
            P[15, :] = phi * P[15, :] + (1.0 - phi) * P[im, :]
            P[:, 15] = phi * P[:, 15] + (1.0 - phi) * P[:, im]
        for name, rows, tau in self._markov:  # e_vo, e_th, b_vo -> exp(-dt / tau) of each
            phi = math.exp(-dt / tau)
            setattr(x, name, phi * getattr(x, name))
            _decay(P, rows, phi)
        # P += G Qd G^T: the noise is isotropic, so R drops out (Qd = q * dt)
        P.flat[:: P.shape[0] + 1] += self._qdiag_eff * dt

    def _trim_buffer(self) -> None:
        horizon = self.t_ns - int(self.options.buffer_duration_s * 1e9) if self.t_ns else 0
        while len(self._snapshots) > 1 and self._snapshots[1][0] <= horizon:
            self._snapshots.popleft()
        first = self._snapshots[0][0]
        while self._imu_buffer and self._imu_buffer[0].t_ns <= first:
            self._imu_buffer.popleft()

    # ------------------------------------------------------------------ updates
    def update_pose(self, z: PoseMeasurement) -> UpdateResult:
        """Apply the VO pose ``z`` at its stamp (re-propagating newer IMU samples if delayed)."""
        if self.t_ns is None or self._last is None:
            return UpdateResult(z.t_ns, np.zeros(6), np.eye(6), math.nan, False,
                                "not_initialized")
        if z.t_ns > self.t_ns:
            return self._reject(z, "future")
        if self.last_pose_ns is not None and z.t_ns <= self.last_pose_ns:
            # at or before a pose already used: a duplicate, or older than one (rewinding to
            # it would replay the newer update without that pose's successor information)
            return self._reject(z, "out_of_order")
        result = self._at_stamp(z.t_ns, lambda: self._update_now(z))
        return self._reject(z, "too_old") if result is None else result

    def _at_stamp(self, t_ns: int, apply: Callable[[], _T]) -> _T | None:
        """
        Run ``apply`` with the filter at ``t_ns``, then bring it back to the current time.

        At the current time it runs at once; else (a delayed pose) the filter rewinds to the
        latest snapshot at or before ``t_ns``, propagates to it, runs ``apply``, stores the
        result as a snapshot and re-propagates the newer IMU samples. Returns None (nothing
        run) when ``t_ns`` is older than the buffer.
        """
        assert self.t_ns is not None
        if t_ns == self.t_ns:
            result = apply()
            self._snapshot_now()
            return result
        snap, k = None, len(self._snapshots)
        for entry in reversed(self._snapshots):  # stamps ascend: the latest at or before t_ns
            k -= 1
            if entry[0] <= t_ns:
                snap = entry
                break
        if snap is None:
            return None
        later: list[ImuSample] = []  # the buffer's samples after the snapshot, newest last
        for s in reversed(self._imu_buffer):
            if s.t_ns <= snap[0]:
                break
            later.append(s)
        later.reverse()
        t_now, last_now = self.t_ns, self._last
        self.x, self.P = snap[1].copy(), snap[2].copy()
        self.t_ns, self._last = snap[0], snap[3]
        kept_snapshots = list(itertools.islice(self._snapshots, k + 1))  # up to the one taken
        while kept_snapshots and kept_snapshots[-1][0] >= t_ns:
            kept_snapshots.pop()  # the one at t_ns itself is replaced by the result's
        replay: list[ImuSample] = []
        for s in later:
            if s.t_ns <= t_ns:
                self._integrate(self._last, s)
                self._last, self.t_ns = s, s.t_ns
            else:
                replay.append(s)
        if self.t_ns < t_ns and replay:
            mid = interpolate_imu(self._last, replay[0], t_ns)
            self._integrate(self._last, mid)
            self._last, self.t_ns = mid, mid.t_ns
        result = apply()
        self._snapshots = deque(kept_snapshots)
        self._snapshots.append((self.t_ns, self.x.copy(), self.P.copy(), self._last))
        for s in replay:
            self._integrate(self._last, s)
            self._last, self.t_ns = s, s.t_ns
        assert self.t_ns == t_now and self._last is last_now
        self._since_snapshot = 0
        return result

    def _snapshot_now(self) -> None:
        """
        Store the current (just updated) state for delayed updates.

        A later delayed update rewinds to the newest snapshot at or before its stamp; without
        this one it would rewind past an update applied "now" and drop it (poses 0-1 IMU samples
        late on a 20 Hz drive: 17 % of the updates were lost). A snapshot at the same stamp
        (the periodic one, taken before the update) is replaced.
        """
        assert self.t_ns is not None and self._last is not None
        if self._snapshots and self._snapshots[-1][0] == self.t_ns:
            self._snapshots.pop()
        self._snapshots.append((self.t_ns, self.x.copy(), self.P.copy(), self._last))
        self._since_snapshot = 0

    def _reject(self, z: PoseMeasurement, reason: str) -> UpdateResult:
        self.rejected += 1
        return UpdateResult(z.t_ns, np.zeros(6), np.eye(6), math.nan, False, reason)

    def measurement_noise(self, z: PoseMeasurement, increment: bool | None = None) -> Array:
        """
        Measurement covariance R (6x6) of a pose, or of an increment (``vo_relative``).

        VO-supplied (``use_vo_covariance``, poses only), or from ``vo_sigma_p`` [m] * lambda and
        ``vo_sigma_theta`` (``vo_increment_sigma_*`` for increments, the translation's std
        combined with ``vo_increment_sigma_rel`` times the step). ``increment``: which of the
        two (default: what ``vo_relative`` measures).
        """
        o = self.options
        if self._rel if increment is None else increment:
            sp, st_ = o.vo_increment_sigma_p * self.x.scale, o.vo_increment_sigma_theta
            c = self.x.clone
            if o.vo_increment_sigma_rel > 0.0 and c is not None:  # and a share of the step
                step = float(np.linalg.norm(np.asarray(z.p_VC) - c.p_VC))  # [VO units]
                sp = math.hypot(sp, o.vo_increment_sigma_rel * step)
        elif o.use_vo_covariance and z.R is not None:
            return np.asarray(z.R, dtype=np.float64)
        else:
            sp, st_ = o.vo_sigma_p * self.x.scale, o.vo_sigma_theta
        return np.diag([sp * sp] * 3 + [st_ * st_] * 3)

    def _update_now(self, z: PoseMeasurement) -> UpdateResult:
        """Joseph-form update at the current time; NIS gate; inject and reset."""
        self.last_pose_ns = z.t_ns
        if self._rel and self.x.clone is None:
            self._set_clone(z)
            return self._reject(z, "no_clone")
        if self._hyb:
            self._pose_holding_scale(z)
        H, r = self._model(self.x, z)  # r = z - h(x)
        R = self.measurement_noise(z)
        # after a re-anchor in relative mode the filter, not the VO, is what was off (its
        # velocity: re-cloning alone does not fix it), so the next increment is taken as it is
        gate = math.inf if self._ungate_next else self._gate
        self._ungate_next = False
        if self.options.update_iterations > 1:
            S, nis, ok = self._iterated(z, H, r, R, gate)
        else:
            S, nis, ok = self._kalman(H, r, R, gate, mask=self._pose_mask())
        if self._rel:  # the next increment starts here, whether this one was taken or not
            self._set_clone(z)
        if S is None:
            return self._reject(z, "singular")
        if not ok:
            self.rejected += 1
            self.consecutive_rejections += 1
            self.state_at_update = (z.t_ns, self.x.copy(), self.sigma())
            return UpdateResult(z.t_ns, r, S, nis, False, "gated", R)
        self.updates += 1
        self.consecutive_rejections = 0
        if self._repivot_on:
            self._repivot()
        self.state_at_update = (z.t_ns, self.x.copy(), self.sigma())
        return UpdateResult(z.t_ns, r, S, nis, True, "", R)

    def _repivot(self) -> None:
        """
        Move the scale's pivot to the camera now; p_VW and P follow, every prediction unchanged.

        ``z_p = lambda R_VW (p_WC - p_pivot) + p_VW``: with the pivot at p' the same prediction
        needs ``p_VW' = p_VW + lambda R_VW (p' - p_pivot)``, so the error state transforms as
        ``dp_VW' = dp_VW + lambda R_VW d ds - lambda R_VW [d]x dth_VW`` (d = p' - p_pivot), and
        P <- T P T^T with that T.
        """
        x = self.x
        p_WC, _, _ = measurement.camera_at_pose_time(x, self._rate(x), self.td_position_weight())
        d = p_WC - x.p_pivot
        lam = x.scale
        R_VW = quat_to_rot(x.q_VW)
        J = np.zeros((3, st.N_ERR))
        J[:, st.S] = lam * (R_VW @ d)
        J[:, st.TH_VW] = -lam * R_VW @ skew(d)
        Ja = J[:, self.active]
        rows = self._pvw_rows
        P = self.P
        P[rows, :] += Ja @ P
        P[:, rows] += P @ Ja.T
        x.p_VW = x.p_VW + lam * (R_VW @ d)
        x.p_pivot = p_WC

    def _rate(self, x: NominalState) -> Array | None:
        """
        Return the body's bias-free angular rate now (3,) [rad/s] for the clock offset's model.

        None when td is not estimated (the prediction then needs no rate).
        """
        if not self._td or self._last is None:
            return None
        return np.asarray(self._last.w, dtype=np.float64) - x.b_g

    def _model(self, x: NominalState, z: PoseMeasurement) -> tuple[Array, Array]:
        """Return the measurement Jacobian on P's dims (6 x dim P) and the residual (6,)."""
        if not self._rel:
            w, f = self._rate(x), self.td_position_weight()
            return (measurement.jacobian(x, w, f)[:, self.active],
                    measurement.residual(x, z, w, f))
        assert x.clone is not None
        H, Hc = measurement.relative_jacobian(x, x.clone, z.t_ns)
        return (np.hstack([H[:, self.active], Hc]),
                measurement.relative_residual(x, x.clone, z))

    def _pose_holding_scale(self, z: PoseMeasurement) -> None:
        """
        Apply the pose ``z`` in V with lambda held (``vo_relative_with_poses``).

        A Schmidt (consider) update: the gain's rows of s (and m) are zero, so the VO's
        accumulated drift, which a pose carries, keeps the position and heading on the VO's map
        but cannot move lambda; S still holds lambda's uncertainty. Gated like a pose; its NIS
        is not counted (the increment's is).
        """
        w, f = self._rate(self.x), self.td_position_weight()
        H = self._embed(measurement.jacobian(self.x, w, f))
        r = measurement.residual(self.x, z, w, f)
        hold = [st.S] + ([self._im] if self._wander else [])
        self._kalman(H, r, self.measurement_noise(z, increment=False), self._gate, hold)

    def _embed(self, H_full: Array) -> Array:
        """Return a Jacobian on the N_ERR layout (k x N_ERR) on P's dims (no clone terms)."""
        H = H_full[:, self.active]
        return np.pad(H, ((0, 0), (0, st.N_CLONE))) if self._rel else H

    def _inject(self, x: NominalState, dx_a: Array) -> None:
        """Apply the correction ``dx_a`` on P's dims to ``x`` (the clone's part to its clone)."""
        dx = np.zeros(st.N_ERR)
        dx[self.active] = dx_a[:self._n]
        x.inject(dx)
        if self._rel and x.clone is not None:
            x.clone = x.clone.injected(dx_a[self._n:])

    def _set_clone(self, z: PoseMeasurement) -> None:
        """
        Clone the current position and attitude (and remember ``z``) for the next increment.

        The clone's rows and columns of P become those of dp and dth: P <- T P T^T with T the
        identity but for the clone's rows, which pick p and th.
        """
        x = self.x
        x.clone = Clone(x.p_WI.copy(), x.q_WI.copy(), np.asarray(z.p_VC, float).copy(),
                        np.asarray(z.q_VC, float).copy(), z.t_ns)
        c = np.arange(self._n, self._n + st.N_CLONE)
        src = np.r_[0:3, 6:9]  # dp, dth in the active layout (the first 16 are always active)
        self.P[c, :] = self.P[src, :]
        self.P[:, c] = self.P[:, src]

    def _iterated(self, z: PoseMeasurement, H: Array, r: Array, R: Array,
                  gate: float) -> tuple[Array | None, float, bool]:
        """
        Apply the iterated EKF update (Gauss-Newton on the posterior), gated on the first NIS.

        With a precise VO and a wide prior on s, one linearisation of lambda = exp(s) overshoots
        (a step of -0.65 in s is a factor 0.52, not the linear 0.35) and the filter diverges.
        Each iteration re-linearises h at x_i = x_0 ⊞ dx_i:
        dx_i+1 = K_i (z - h(x_i) + H_i dx_i), K_i = P H_i^T (H_i P H_i^T + R)^-1, until the step
        changes by less than 1e-9 or ``update_iterations`` are done; P from the last K, H (Joseph
        form). The error of x_i against x_0 is taken as dx_i (exact for every additive state,
        first order for the rotations).
        """
        P0 = self.P
        PHt = P0 @ H.T
        S = 0.5 * (H @ PHt + R + (H @ PHt + R).T)
        try:
            S_inv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return None, math.nan, False
        nis = float(r @ S_inv @ r)
        if not np.isfinite(nis) or nis > gate:
            return S, nis, False
        x0 = self.x
        mask = self._pose_mask()
        K = PHt @ S_inv if mask is None else (PHt @ S_inv) * mask
        dx_a = K @ r
        Hi = H
        for _ in range(self.options.update_iterations - 1):
            xi = x0.copy()
            self._inject(xi, dx_a)
            Hi, ri = self._model(xi, z)
            PHt_i = P0 @ Hi.T
            S_i = Hi @ PHt_i + R
            try:
                K = PHt_i @ np.linalg.inv(0.5 * (S_i + S_i.T))
            except np.linalg.LinAlgError:
                break
            if mask is not None:
                K = K * mask
            new = K @ (ri + Hi @ dx_a)
            done = float(np.max(np.abs(new - dx_a))) < 1e-9
            dx_a = new
            if done:
                break
        IKH = np.eye(P0.shape[0]) - K @ Hi
        P = IKH @ P0 @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        self._inject(self.x, dx_a)
        self._refresh_noise()
        return S, nis, True

    def td_position_weight(self) -> float:
        """
        Return td's weight in the predicted position, f in [0, 1] (1 without the clock offset).

        td is learned from the orientation; its effect on the position (``f v td`` and, in S,
        the position's dependence on td) comes in as it is learned: 0 while its std is at its
        prior ``sigma_time_offset0``, rising linearly to 1 at ``time_offset_position_sigma``.
        With all of it from the start, an unlearned td (a short, straight drive: make demo's
        14 s bag kept 46-48 ms) discounts the along-track positions for the whole run; held
        out until learned and then let in at once, the learned offset moves the predicted
        positions by v td (1.4 m on KITTI 00) within seconds and jolts the filter.
        """
        if not self._td:
            return 1.0
        o = self.options
        lo, hi = o.time_offset_position_sigma, o.sigma_time_offset0
        if hi <= lo:
            return 1.0
        return min(1.0, max(0.0, (hi - self._td_sigma()) / (hi - lo)))

    def _td_sigma(self) -> float:
        """Return td's std [s] (only with the clock offset estimated)."""
        return math.sqrt(max(float(self.P[self._itd, self._itd]), 0.0))

    def _pose_mask(self) -> Array | None:
        """Return the pose update's gain mask (dim P x 6) for the clock offset, None without it."""
        if self._pose_gain_mask is None:
            return None
        if self.P[st.S, st.S] > self.options.time_offset_hold_scale_sigma**2:
            return self._pose_gain_hold
        return self._pose_gain_mask

    def _kalman(self, H: Array, r: Array, R: Array, gate: float,
                hold: list[int] | None = None,
                mask: Array | None = None) -> tuple[Array | None, float, bool]:
        """
        Joseph-form update with residual ``r`` = z - h(x) on the active error states.

        Returns (S, NIS, applied); S is None when it is singular. Nothing changes unless applied.
        ``hold``: rows of P whose states the update leaves as they are (their gain zeroed; the
        Joseph form keeps P right for any gain). ``mask`` (dim P x len r): multiplies the gain
        elementwise (0: that residual does not move that state).
        """
        PHt = self.P @ H.T
        S = H @ PHt + R  # S = H P H^T + R
        S = 0.5 * (S + S.T)
        try:
            S_inv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return None, math.nan, False
        nis = float(r @ S_inv @ r)  # NIS = y^T S^-1 y
        if not np.isfinite(nis) or nis > gate:
            return S, nis, False
        K = PHt @ S_inv  # K = P H^T S^-1
        if mask is not None:
            K = K * mask
        if hold:
            K[hold, :] = 0.0
        dx_a = K @ r
        IKH = np.eye(self.P.shape[0]) - K @ H
        P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form
        self.P = 0.5 * (P + P.T)
        self._inject(self.x, dx_a)  # x <- x ⊞ dx, then dx = 0
        self._refresh_noise()
        return S, nis, True

    def update_zero_velocity(self, sigma_mps: float) -> bool:
        """
        Zero-velocity update (standstill): v_WI = 0 with std ``sigma_mps`` [m/s] per axis.

        Not gated (the caller decides the vehicle stands still); applied at the current time.
        """
        if self.t_ns is None:
            return False
        H_full = np.zeros((3, st.N_ERR))
        H_full[:, st.V] = np.eye(3)
        _, _, ok = self._kalman(self._embed(H_full), -self.x.v_WI.copy(),
                                np.eye(3) * sigma_mps**2, math.inf)
        if ok:
            self._snapshot_now()
        return ok

    # ------------------------------------------------------------------ vision frame
    def translate_world(self, d: Array) -> None:
        """
        Move the world frame's origin by -``d`` (3,) [m]: every position in W gains ``d``.

        The state, its clone and every buffered snapshot, with the scale's pivot, so each
        prediction of the VO stays as it was (the origin of W is arbitrary).
        """
        d = np.asarray(d, dtype=np.float64)
        states = [self.x] + [snap[1] for snap in self._snapshots]
        if self.state_at_update is not None:
            states.append(self.state_at_update[1])
        for x in states:
            x.p_WI = x.p_WI + d
            x.p_pivot = x.p_pivot + d
            if x.clone is not None:
                x.clone = dataclasses.replace(x.clone, p_WI=x.clone.p_WI + d)

    def anchor(self, z: PoseMeasurement) -> None:
        """Start measuring VO from ``z``: anchor the vision frame at it."""
        self.anchor_vision_frame(z)

    def anchor_vision_frame(self, z: PoseMeasurement, rotation: bool = True) -> None:
        """
        Anchor the vision frame at ``z``.

        Set q_VW (if ``rotation``) and p_VW so that the current state predicts ``z``'s position
        (and orientation) exactly; keeps lambda.
        """
        self._set_anchor(z, rotation)
        if self._rel:
            self._set_clone(z)
        self.last_pose_ns = z.t_ns
        if self.t_ns is not None and self._last is not None:
            self.restart_history()

    def _set_anchor(self, z: PoseMeasurement, rotation: bool) -> None:
        x = self.x
        # the camera when the pose was taken (td after its stamp, with the clock offset)
        p_WC, _, q_WI = measurement.camera_at_pose_time(x, self._rate(x),
                                                        self.td_position_weight())
        if rotation:
            q_WC = quat_multiply(q_WI, x.q_IC)
            x.q_VW = quat_normalize(quat_multiply(z.q_VC, quat_conjugate(q_WC)))
        x.p_pivot = p_WC
        x.p_VW = z.p_VC.copy()
        if self._vo_err:  # the anchor pose defines the frame: its error starts again
            x.e_vo = np.zeros(3)
            _restart_dims(self.P, self._evo_rows, (self.options.vo_error_sigma * x.scale) ** 2)
        if self._vo_rot_err and rotation:  # ... and so does its orientation error
            x.e_th = np.zeros(3)
            _restart_dims(self.P, self._eth_rows, self.options.vo_rotation_error_sigma**2)

    def reanchor(self, z: PoseMeasurement, new_map: bool = True,
                 sigma_s: float | None = None, scale: float | None = None) -> None:
        """
        Re-anchor the vision frame at ``z``.

        ``new_map=True`` (the VO re-initialised: a new V with a new unit): re-anchor rotation and
        position, reset the V-frame covariance and inflate the scale's variance.
        ``new_map=False`` (persistent rejections: the VO jumped within its map): re-anchor the
        position only, so a VO glitch cannot rotate the rest of the trajectory.
        ``sigma_s``: std of s for the new map when its lambda was measured (else
        ``reanchor_sigma_s``); with ``new_map=False``, s's std is opened to at least it (the
        filter, not the VO, judged wrong). ``scale``: that measured lambda [VO units / m] (else
        lambda keeps its value). Applied at the pose's stamp, like a delayed update.
        """
        self.consecutive_rejections = 0
        if self.t_ns is None or self._last is None:
            return
        self.last_pose_ns = max(self.last_pose_ns or z.t_ns, z.t_ns)
        # at the pose's stamp: the state then is what z's position and orientation belong to
        # (a delayed pose anchored on the current state was off by the motion since its stamp)
        if z.t_ns > self.t_ns or self._at_stamp(
                z.t_ns, lambda: self._reanchor_now(z, new_map, sigma_s, scale)) is None:
            self._reanchor_now(z, new_map, sigma_s, scale)  # too old for the buffer: now
            self.restart_history()

    def _reanchor_now(self, z: PoseMeasurement, new_map: bool, sigma_s: float | None,
                      scale: float | None) -> bool:
        """Re-anchor at the current state (see :meth:`reanchor`); returns True."""
        o = self.options
        if scale is not None:
            self.x.s = math.log(scale)
        self._set_anchor(z, rotation=new_map)
        if self._rel:  # an increment across a jump or into a new map means nothing
            self._set_clone(z)
            self._ungate_next = not new_map  # persistent rejections: see _update_now
        if not new_map and sigma_s is not None:
            # the filter judged wrong (a wrong lambda gates every update): lambda's variance
            # opened to sigma_s
            self.P[st.S, st.S] = max(self.P[st.S, st.S], sigma_s**2)
        if new_map:
            # a new V: its frame errors restart as at the filter start (the anchor defines
            # it); the camera-IMU extrinsics and everything else keep their covariance
            sig = self.default_sigmas(1.0)
            for i, dim in enumerate(self.active):
                if st.TH_VW.start <= dim < st.P_VW.stop:
                    _restart_dims(self.P, i, sig[dim] ** 2)
            if sigma_s is None:
                self.P[st.S, st.S] = max(self.P[st.S, st.S], o.reanchor_sigma_s**2)
            else:  # lambda of the new map was measured: its error is independent of the rest
                _restart_dims(self.P, st.S, sigma_s**2)
            if self._wander:  # a new unit: its mean starts again from it
                if sigma_s is None:
                    self.P[st.S, st.S] = max(self.P[st.S, st.S] - o.scale_wander_sigma**2,
                                             0.0)
                self._start_mean()
        return True

    # ------------------------------------------------------------------ read-out
    def sigma(self) -> Array:
        """Std devs (N_ERR,) of the error state (0 for fixed dims)."""
        out = np.zeros(st.N_ERR)
        out[self.active] = np.sqrt(np.maximum(np.diag(self.P)[:self._n], 0.0))
        return out

    @property
    def time_offset(self) -> tuple[float, float] | None:
        """Return the VO's clock offset td and its std [s] when estimated, else None."""
        if not self._td:
            return None
        return self.x.td, self._td_sigma()

    @property
    def scale(self) -> float:
        """Return the current lambda [VO units per metre]."""
        return self.x.scale

    def scale_sigma(self) -> float:
        """Std of lambda [VO units per metre] (first order: lambda * std(s))."""
        return self.x.scale * math.sqrt(max(self.P[st.S, st.S], 0.0))

    def mean_scale(self) -> tuple[float, float] | None:
        """
        Return the unit-wander model's mean unit exp(m) and its std [VO units per metre].

        None with the model off (``scale_wander_sigma`` 0): lambda is then the only unit.
        """
        if not self._wander:
            return None
        mean = math.exp(self.x.m)
        return mean, mean * math.sqrt(max(self.P[self._im, self._im], 0.0))
