"""Filter initialisation: standstill detection and VO-IMU alignment (lambda, v0, gravity).

Alignment (VINS-Mono / Kneip 2011 style, linear least squares): over a window of VO camera poses
``(z_k, q_VC,k)`` and the IMU samples between them, with mu = 1/lambda,

    mu (z_k - z_0) - v0 t_k - 1/2 g_V t_k^2 + B_k b_a = A_k + R_VI,k p_IC - R_VI,0 p_IC

where ``A_k``/``B_k`` double-integrate the specific force / the rotation from t_0 to t_k using the
VO orientations ``R_VI,k = R_VC,k R_CI`` and the gyro between frames. Unknowns: mu, v0 (in V,
metric), g_V (|g_V| constrained to the gravity magnitude by tangent-space refinement) and the
accelerometer bias (with a zero-mean prior). Everything is expressed in the VO frame rotated but
metric, so no attitude guess is needed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from vio_ros.core.eskf import NS, ImuSample, interpolate_imu
from vio_ros.core.geometry import Array, quat_to_rot, rot_between, so3_exp
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import InitOptions


@dataclass
class StaticInit:
    """Result of a standstill window: mean specific force (3,) and gyro bias (3,) in I."""

    accel_mean: Array
    gyro_bias: Array
    t_ns: int


def detect_static(samples: list[ImuSample], options: InitOptions,
                  gravity: float) -> StaticInit | None:
    """Standstill over ``samples`` (whole window) -> StaticInit, else None."""
    if len(samples) < 10:
        return None
    w = np.array([s.w for s in samples])
    a = np.array([s.a for s in samples])
    a_norm = np.linalg.norm(a, axis=1)
    if (np.max(np.std(w, axis=0)) > options.static_gyro_std
            or float(np.std(a_norm)) > options.static_accel_std
            or float(np.max(np.std(a, axis=0))) > options.static_accel_std
            or abs(float(np.mean(a_norm)) - gravity) > 0.05 * gravity):
        return None
    return StaticInit(a.mean(axis=0), w.mean(axis=0), samples[-1].t_ns)


@dataclass
class AlignmentResult:
    """VO-IMU alignment: lambda and its std, v0 (3,) and g (3,) in V (metric), b_a (3,) in I."""

    scale: float
    scale_sigma: float
    v0_V: Array
    g_V: Array
    b_a: Array
    residual_rms_m: float
    frames: int

    @property
    def rel_sigma(self) -> float:
        """std(lambda) / lambda."""
        return self.scale_sigma / self.scale


def _integrals(imu: list[ImuSample], poses: list[PoseMeasurement], R_CI: Array,
               b_g: Array) -> tuple[Array, Array, Array, Array, Array]:
    """Per VO frame k: t_k [s], A_k (3,), B_k (3x3), R_VI,k (3x3), rows ordered like poses."""
    t0 = poses[0].t_ns
    n = len(poses)
    times = np.array([(p.t_ns - t0) * NS for p in poses])
    A = np.zeros((n, 3))
    B = np.zeros((n, 3, 3))
    R_VI = np.array([quat_to_rot(p.q_VC) @ R_CI for p in poses])
    # cumulative double integrals: position-like (A, B) and velocity-like (dA, dB)
    pos = np.zeros(3)
    vel = np.zeros(3)
    posB = np.zeros((3, 3))
    velB = np.zeros((3, 3))
    k = 0  # index of the VO frame whose rotation anchors the current interval
    R = R_VI[0].copy()
    j = 1  # next VO frame to record
    t_end = poses[-1].t_ns
    inside = [s for s in imu if t0 < s.t_ns < t_end]
    before = [s for s in imu if s.t_ns <= t0]
    after = [s for s in imu if s.t_ns >= t_end]
    if not before or not after:
        raise ValueError("IMU samples do not span the VO window")
    first = before[-1] if before[-1].t_ns == t0 else interpolate_imu(
        before[-1], inside[0] if inside else after[0], t0)
    samples = [first, *inside, after[0]]
    for s0, s1 in itertools.pairwise(samples):
        while k + 1 < n and poses[k + 1].t_ns <= s0.t_ns:
            k += 1
            R = R_VI[k].copy()
        dt = (s1.t_ns - s0.t_ns) * NS
        R1 = R @ so3_exp((0.5 * (s0.w + s1.w) - b_g) * dt)
        Rm = 0.5 * (R + R1)
        f = 0.5 * (R @ s0.a + R1 @ s1.a)
        pos = pos + vel * dt + 0.5 * f * dt * dt
        vel = vel + f * dt
        posB = posB + velB * dt + 0.5 * Rm * dt * dt
        velB = velB + Rm * dt
        R = R1
        # record at the frames whose stamps fall inside this step
        while j < n and poses[j].t_ns <= s1.t_ns:
            back = (s1.t_ns - poses[j].t_ns) * NS  # step back to the frame stamp
            A[j] = pos - vel * back
            B[j] = posB - velB * back
            j += 1
    return times, A, B, R_VI, np.array([p.p_VC for p in poses])


def align(imu: list[ImuSample], poses: list[PoseMeasurement], *, q_IC: Array, p_IC: Array,
          b_g: Array, gravity: float, accel_bias_prior: float,
          fixed_scale: float | None = None, g_V_fixed: Array | None = None,
          position_sigma_floor: float = 0.0) -> AlignmentResult | None:
    """Solve the VO-IMU alignment over ``poses`` (>= 3) and the IMU samples spanning them.

    ``fixed_scale`` fixes lambda (then only v0, g, b_a are solved); ``g_V_fixed`` fixes gravity
    in V. ``position_sigma_floor`` [m] is the smallest per-axis residual std used for the
    covariance. Returns None when the problem is degenerate or gives a non-positive scale.
    """
    if len(poses) < 3:
        return None
    R_IC = quat_to_rot(q_IC)
    try:
        t, A, B, R_VI, z = _integrals(imu, poses, R_IC.T, b_g)
    except ValueError:
        return None
    n = len(poses)
    dz = z - z[0]
    lever = np.einsum("kij,j->ki", R_VI, p_IC) - R_VI[0] @ p_IC
    rhs0 = (A + lever)[1:].reshape(-1)
    rows = 3 * (n - 1)

    def solve(g_dir: Array | None, free_g: bool) -> tuple[Array, Array, Array] | None:
        cols: list[np.ndarray] = []
        if fixed_scale is None:
            cols.append(dz[1:].reshape(-1, 1))  # mu
        cols.append(np.kron(-t[1:].reshape(-1, 1), np.eye(3)))  # v0
        basis = np.zeros((3, 0))
        rhs = rhs0.copy()
        if fixed_scale is not None:
            rhs = rhs - (dz[1:] / fixed_scale).reshape(-1)
        if free_g:
            cols.append(np.kron(-0.5 * t[1:].reshape(-1, 1) ** 2, np.eye(3)))
        elif g_dir is not None:
            g0 = gravity * g_dir
            rhs = rhs + (0.5 * t[1:, None] ** 2 * g0[None, :]).reshape(-1)
            if g_V_fixed is None:
                # tangent basis of the gravity direction: 2 unknowns
                a = np.array([1.0, 0.0, 0.0]) if abs(g_dir[0]) < 0.9 else np.array([0, 1.0, 0])
                b1 = np.cross(g_dir, a)
                b1 /= np.linalg.norm(b1)
                b2 = np.cross(g_dir, b1)
                basis = gravity * np.stack([b1, b2], axis=1)
                cols.append(np.kron(-0.5 * t[1:].reshape(-1, 1) ** 2, np.eye(3)) @ basis)
        cols.append(B[1:].reshape(rows, 3))  # b_a
        M = np.hstack(cols)
        # prior on b_a (zero mean), as extra rows
        w = 1.0 / accel_bias_prior
        prior = np.zeros((3, M.shape[1]))
        prior[:, -3:] = w * np.eye(3)
        M_aug = np.vstack([M, prior])
        rhs_aug = np.concatenate([rhs, np.zeros(3)])
        sol, *_ = np.linalg.lstsq(M_aug, rhs_aug, rcond=None)
        if not np.all(np.isfinite(sol)):
            return None
        res = M @ sol - rhs
        return sol, res, M_aug

    # 1) free gravity, 2) refine on the sphere |g| = gravity (or use the fixed direction)
    if g_V_fixed is not None:
        g_dir = g_V_fixed / np.linalg.norm(g_V_fixed)
        out = solve(g_dir, free_g=False)
        if out is None:
            return None
        sol, res, M = out
    else:
        out = solve(None, free_g=True)
        if out is None:
            return None
        sol, res, M = out
        g_est = sol[-6:-3]
        if not np.all(np.isfinite(g_est)) or np.linalg.norm(g_est) < 1e-3:
            return None
        g_dir = g_est / np.linalg.norm(g_est)
        for _ in range(4):
            out = solve(g_dir, free_g=False)
            if out is None:
                return None
            sol, res, M = out
            dg = sol[-5:-3]
            a = np.array([1.0, 0.0, 0.0]) if abs(g_dir[0]) < 0.9 else np.array([0, 1.0, 0])
            b1 = np.cross(g_dir, a)
            b1 /= np.linalg.norm(b1)
            b2 = np.cross(g_dir, b1)
            g_new = g_dir + b1 * dg[0] + b2 * dg[1]
            g_dir = g_new / np.linalg.norm(g_new)
        # final solve exactly on the refined direction, tangent unknowns kept for the covariance
    dof = max(res.size - M.shape[1], 1)
    # residuals of a double integration are not white: never trust them below the floor
    sigma2 = max(float(res @ res) / dof, position_sigma_floor**2)
    try:
        cov = sigma2 * np.linalg.inv(M.T @ M)
    except np.linalg.LinAlgError:
        return None
    i = 0
    if fixed_scale is None:
        mu = float(sol[0])
        if not np.isfinite(mu) or mu <= 0.0:
            return None
        sigma_mu = float(np.sqrt(max(cov[0, 0], 0.0)))
        scale = 1.0 / mu
        scale_sigma = sigma_mu / mu**2
        i = 1
    else:
        scale, scale_sigma = fixed_scale, 0.0
    v0 = sol[i:i + 3]
    b_a = sol[-3:]
    return AlignmentResult(scale, scale_sigma, v0, gravity * g_dir, b_a,
                           float(np.sqrt(float(res @ res) / max(res.size, 1))), n)


def world_from_vision(g_V: Array, R_VI0: Array) -> Array:
    """R_WV (3x3): maps gravity g_V to -z of W, yaw chosen so the body x axis at t0 has yaw 0."""
    R_tilt = rot_between(g_V, np.array([0.0, 0.0, -1.0]))  # takes V to a gravity-aligned frame
    x_body = R_tilt @ R_VI0[:, 0]
    yaw = float(np.arctan2(x_body[1], x_body[0])) if np.hypot(x_body[0], x_body[1]) > 1e-6 \
        else 0.0
    c, s = np.cos(-yaw), np.sin(-yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ R_tilt
