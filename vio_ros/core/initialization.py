"""
Filter initialisation: standstill detection and VO-IMU alignment (lambda, v0, gravity).

Alignment (VINS-Mono / Kneip 2011 style, linear least squares) over a window of VO camera poses
and the IMU samples between them, with mu = 1/lambda and one velocity per frame (see
:func:`align`). Everything is expressed in the VO frame, rotated but metric, so no attitude guess
is needed.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.eskf import NS, ImuSample, interpolate_imu
from vio_ros.core.geometry import (
    Array,
    quat_to_rot,
    rot_between,
    so3_exp,
    so3_exp_batch,
    so3_log,
)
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
    # std of the gravity direction [rad] (largest of its two tangent axes); 0 when gravity was
    # given (a standstill's)
    gravity_sigma: float = 0.0
    # the poses the solve used (keyframe_interval_s apart): their stamps (k,) [ns] and the
    # body's velocities there (k, 3) in V [m/s] (v0_V is the first); None when not solved
    keyframe_ns: NDArray[np.int64] | None = None
    keyframe_v_V: Array | None = None

    @property
    def rel_sigma(self) -> float:
        """std(lambda) / lambda."""
        return self.scale_sigma / self.scale


Preintegrated = tuple[float, Array, Array, Array, Array]
PreintegrationCache = dict[tuple[int, int, bytes], Preintegrated]


def _spanning(imu: list[ImuSample], poses: list[PoseMeasurement]) -> list[ImuSample]:
    """
    Return the IMU samples that span the poses' stamps.

    From the last sample at or before the first pose to the first at or after the last one;
    raises ValueError when the samples do not span the poses.
    """
    t_first, t_last = poses[0].t_ns, poses[-1].t_ns
    before = [s for s in imu if s.t_ns <= t_first]
    after = [s for s in imu if s.t_ns >= t_last]
    if not before or not after:
        raise ValueError("IMU samples do not span the VO window")
    inside = [s for s in imu if t_first < s.t_ns < t_last]
    return [before[-1], *inside, after[0]]


def _cut(stream: list[ImuSample], j: int, t0: int, t1: int) -> tuple[list[ImuSample], int]:
    """
    Return the samples spanning [t0, t1] [ns], cut exactly there, and the last index <= t0.

    The search for that index starts at ``j`` (``stream[j]`` <= t0): consecutive pairs pass the
    previous call's index on.
    """
    while j + 1 < len(stream) and stream[j + 1].t_ns <= t0:
        j += 1
    seg = [interpolate_imu(stream[j], stream[j + 1], t0)]
    i = j + 1
    while i < len(stream) and stream[i].t_ns < t1:
        seg.append(stream[i])
        i += 1
    seg.append(interpolate_imu(stream[i - 1], stream[min(i, len(stream) - 1)], t1))
    return seg, j


def _preintegrate(imu: list[ImuSample], poses: list[PoseMeasurement], b_g: Array,
                  cache: PreintegrationCache | None = None) -> list[Preintegrated]:
    """
    Per consecutive pose pair.

    (dt [s], alpha (3,), beta (3,), J_alpha (3x3), J_beta (3x3)) in the IMU frame of the earlier
    pose; alpha/beta integrate the raw specific force, the J's the rotation (so the bias enters as
    ``alpha - J_alpha b_a``).

    ``cache``: the pairs of an earlier call (keyed by both stamps and b_g), reused, and replaced
    by this call's pairs. The IMU stream arrives in order, so a pair's samples do not change
    once a sample at or after its later stamp exists (which this call requires).
    """
    stream = _spanning(imu, poses)
    out: list[Preintegrated] = []
    used: PreintegrationCache = {}
    bias_key = np.asarray(b_g, dtype=np.float64).tobytes()
    j = 0
    for k in range(len(poses) - 1):
        t0, t1 = poses[k].t_ns, poses[k + 1].t_ns
        key = (t0, t1, bias_key)
        if cache is not None and key in cache:
            out.append(cache[key])
            used[key] = cache[key]
            continue
        seg, j = _cut(stream, j, t0, t1)
        R = np.eye(3)
        alpha = np.zeros(3)
        beta = np.zeros(3)
        Ja = np.zeros((3, 3))
        Jb = np.zeros((3, 3))
        for s0, s1 in itertools.pairwise(seg):
            dt = (s1.t_ns - s0.t_ns) * NS
            if dt <= 0.0:
                continue
            R1 = R @ so3_exp((0.5 * (s0.w + s1.w) - b_g) * dt)
            f = 0.5 * (R @ s0.a + R1 @ s1.a)
            Rm = 0.5 * (R + R1)
            alpha = alpha + beta * dt + 0.5 * f * dt * dt
            beta = beta + f * dt
            Ja = Ja + Jb * dt + 0.5 * Rm * dt * dt
            Jb = Jb + Rm * dt
            R = R1
        out.append(((t1 - t0) * NS, alpha, beta, Ja, Jb))
        used[key] = out[-1]
    if cache is not None:
        cache.clear()
        cache.update(used)
    return out


def _tangent_basis(g_dir: Array) -> Array:
    """(3, 2) orthonormal basis of the plane perpendicular to ``g_dir``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(g_dir[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(g_dir, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(g_dir, b1)], axis=1)


_Out = TypeVar("_Out", bound=tuple[Any, ...])


def _refine_gravity(solve: Callable[[Array], _Out | None], g_dir: Array,
                    step: Callable[[_Out], Array]) -> tuple[Array, _Out | None] | None:
    """
    Refine gravity's direction on the sphere |g| = gravity (4 tangent-space steps).

    ``solve(g_dir)``: the linear solve with g along ``g_dir`` (None: degenerate); ``step(out)``:
    the tangent step (2,) [rad] its solution gives. Returns the direction and the final solve's
    output, or None when an intermediate solve fails.
    """
    for _ in range(4):
        out = solve(g_dir)
        if out is None:
            return None
        g_new = g_dir + _tangent_basis(g_dir) @ step(out)
        g_dir = g_new / np.linalg.norm(g_new)
    return g_dir, solve(g_dir)


def _scaled_covariance(A: Array, res: Array) -> Array | None:
    """
    Return the solution's covariance (A^T A)^-1, inflated by chi2/dof when above 1 (None: singular).

    The residuals ``res`` are normalised by the noise model: chi2/dof ~ 1 when it holds.
    """
    dof = max(len(res) - A.shape[1], 1)
    chi2_dof = float(res @ res) / dof
    try:
        return np.asarray(np.linalg.inv(A.T @ A) * max(chi2_dof, 1.0), dtype=np.float64)
    except np.linalg.LinAlgError:
        return None


def _keyframes(poses: list[PoseMeasurement], interval_s: float) -> list[PoseMeasurement]:
    """Return the poses at least ``interval_s`` [s] apart, from the first on (0: all)."""
    if interval_s <= 0.0 or not poses:
        return list(poses)
    kept = [poses[0]]
    for p in poses[1:]:
        if (p.t_ns - kept[-1].t_ns) * NS >= interval_s - 1e-6:
            kept.append(p)
    return kept


@dataclass
class GyroBiasFit:
    """
    The gyro bias fitted to the VO's rotation increments (:func:`fit_gyro_bias`).

    ``b_g`` (3,) [rad/s] in I with its covariance (3, 3) [(rad/s)^2] (from the residuals, the
    clock offset's share included), ``residual_rms_rad``: the rotation residual per keyframe
    pair after the fit [rad] (RMS of the norms), ``pairs``: the pairs used (outliers left out),
    ``t_ns``: the last pose's stamp, ``time_offset_s`` and ``time_offset_sigma_s``: the VO's
    clock offset solved with it (a nuisance; its prior's std where the turns do not show it)
    [s].
    """

    b_g: Array
    covariance: Array
    residual_rms_rad: float
    pairs: int
    t_ns: int
    time_offset_s: float = 0.0
    time_offset_sigma_s: float = 0.0


def _gyro_increment(seg: list[ImuSample], b_g: Array) -> tuple[Array, Array]:
    """
    Integrate the gyro over ``seg`` (midpoint rule) less ``b_g`` [rad/s] (3,).

    Returns dR (3, 3), the rotation from the first sample's IMU frame to the last's, and J (3, 3)
    with dR(b_g + d) ~ dR(b_g) Exp(-J d) to first order [s]: J = dR^T sum_k dt_k R_k, with R_k
    the rotation after step k.
    """
    w = np.array([s.w for s in seg])
    dt: Array = np.diff(np.array([s.t_ns for s in seg], dtype=np.int64)).astype(np.float64) * NS
    D = so3_exp_batch((0.5 * (w[1:] + w[:-1]) - b_g) * dt[:, None])
    R = np.eye(3)
    S = np.zeros((3, 3))
    for k in np.nonzero(dt > 0.0)[0]:
        R = R @ D[k]
        S += dt[k] * R
    return R, R.T @ S


def fit_gyro_bias(imu: list[ImuSample], poses: list[PoseMeasurement], *, q_IC: Array,
                  keyframe_interval_s: float = 0.5, iterations: int = 2,
                  outlier_rad: float = 0.02, time_offset_sigma_s: float = 0.2,
                  ) -> GyroBiasFit | None:
    """
    Fit the gyro bias [rad/s] to the VO's rotations over ``poses`` (no standstill needed).

    Rotations carry no scale, so the VO's rotation increments between poses
    ``keyframe_interval_s`` apart (R_VI = R_VC R_CI, ``q_IC`` the camera in I) measure the
    gyro's: Gauss-Newton on sum_k |Log(dR_gyro,k(b_g)^T dR_VO,k)|^2, re-integrating at each
    iterate (VINS-Mono's gyroscope bias calibration). The VO's clock offset td (a pose stamped
    t shows the camera at t + td) is solved with it, as a nuisance with a zero-mean prior of
    std ``time_offset_sigma_s`` [s]: to first order it adds (w_k+1 - dR_k^T w_k) td to pair k's
    residual, which a turn that speeds up would otherwise put into the bias (S-PTAM's 113 ms on
    KITTI 00: 0.01 rad/s about z). At the second iterate (or the only one), pairs whose residual
    exceeds ``outlier_rad`` [rad] and 4x the median are left out (a VO glitch). Returns None
    with fewer than 3 pairs or when the IMU does not span the poses.
    """
    kept = _keyframes(poses, keyframe_interval_s)
    if len(kept) < 4:
        return None
    try:
        stream = _spanning(imu, kept)
    except ValueError:
        return None
    R_CI = quat_to_rot(q_IC).T
    R_VI = [quat_to_rot(p.q_VC) @ R_CI for p in kept]
    dR_vo = [a.T @ b for a, b in itertools.pairwise(R_VI)]
    segs = []
    j = 0
    for p0, p1 in itertools.pairwise(kept):
        seg, j = _cut(stream, j, p0.t_ns, p1.t_ns)
        segs.append(seg)
    b = np.zeros(3)
    use = np.ones(len(segs), dtype=bool)
    for it in range(iterations):
        inc = [_gyro_increment(seg, b) for seg in segs]
        r = np.array([so3_log(R.T @ Rv) for (R, _), Rv in zip(inc, dR_vo, strict=True)])
        if it == 1 or iterations == 1:
            norm = np.linalg.norm(r, axis=1)
            use = ~((norm > outlier_rad) & (norm > 4.0 * np.median(norm)))
            if use.sum() < 3:
                return None
        # [d b_g, td] per pair: r + J d - c td, c = w_k+1 - dR^T w_k (bias-free rates)
        A = [np.hstack([J, -((seg[-1].w - b) - R.T @ (seg[0].w - b))[:, None]])
             for (R, J), seg in zip(inc, segs, strict=True)]
        idx = np.nonzero(use)[0]
        H = sum((A[k].T @ A[k] for k in idx), np.zeros((4, 4)))
        g = sum((A[k].T @ r[k] for k in idx), np.zeros(4))
        H[3, 3] += float(np.mean(r[use] ** 2)) / time_offset_sigma_s**2  # the td prior
        x = -np.linalg.solve(H, g)
        b = b + x[:3]
    # the residuals at the last step, to first order
    r = r + np.array([a @ x for a in A])
    n = int(use.sum())
    sse = float(np.sum(r[use] ** 2))
    var = sse / max(3 * n - 4, 1)
    cov = np.asarray(var * np.linalg.inv(H), dtype=np.float64)
    return GyroBiasFit(b_g=b, covariance=cov[:3, :3].copy(), pairs=n,
                       residual_rms_rad=float(np.sqrt(sse / n)), t_ns=kept[-1].t_ns,
                       time_offset_s=float(x[3]), time_offset_sigma_s=float(np.sqrt(cov[3, 3])))


def _window(imu: list[ImuSample], poses: list[PoseMeasurement], q_IC: Array, b_g: Array,
            keyframe_interval_s: float, cache: PreintegrationCache | None = None,
            ) -> tuple[list[PoseMeasurement], list[Preintegrated], list[Array], Array] | None:
    """
    Return the alignment's data: poses kept, their preintegrated IMU, R_VI per pose, p_VC (n, 3).

    Poses at least ``keyframe_interval_s`` apart (0: all); None with fewer than 3 or when the
    IMU does not span them.
    """
    poses = _keyframes(poses, keyframe_interval_s)
    if len(poses) < 3:
        return None
    try:
        pre = _preintegrate(imu, poses, b_g, cache)
    except ValueError:
        return None
    R_CI = quat_to_rot(q_IC).T
    return (poses, pre, [quat_to_rot(p.q_VC) @ R_CI for p in poses],
            np.array([p.p_VC for p in poses]))


def align(imu: list[ImuSample], poses: list[PoseMeasurement], *, q_IC: Array, p_IC: Array,
          b_g: Array, gravity: float, accel_bias_prior: float,
          fixed_scale: float | None = None, g_V_fixed: Array | None = None,
          position_sigma_floor: float = 0.02, velocity_sigma: float = 0.05,
          keyframe_interval_s: float = 0.0,
          preintegration_cache: PreintegrationCache | None = None) -> AlignmentResult | None:
    """
    Solve the VO-IMU alignment over ``poses`` (>= 3) and the IMU samples spanning them.

    Per-frame velocities (VINS-Mono style), so no error accumulates over the window: for every
    consecutive pair k, k+1 (V metric-rotated, R_k = R_VI,k from the VO orientations)

        mu dz_k - v_k dt - g dt^2/2 + R_k J_a b_a = R_k alpha_k + (R_k+1 - R_k) p_IC
        v_k+1 - v_k - g dt          + R_k J_b b_a = R_k beta_k

    weighted by ``position_sigma_floor`` [m] and ``velocity_sigma`` [m/s], with a zero-mean prior
    of std ``accel_bias_prior`` on b_a. Unknowns: mu = 1/lambda (unless ``fixed_scale``), g_V
    (unless ``g_V_fixed``; |g| = gravity by tangent-space refinement), b_a, every v_k. Returns
    None when degenerate or when the scale comes out non-positive.

    ``keyframe_interval_s``: use only poses at least this far apart. VO noise on the short
    displacements ``dz`` (a noisy regressor) biases mu towards 0 (lambda too large); longer
    baselines make that bias negligible. ``preintegration_cache``: a dict the caller keeps
    between calls over a growing window (see :func:`_preintegrate`).
    """
    window = _window(imu, poses, q_IC, b_g, keyframe_interval_s, preintegration_cache)
    if window is None:
        return None
    poses, pre, R, z = window
    n = len(poses)
    m = n - 1
    # column layout: [mu?] [g (3) or tangent (2)] [b_a (3)] [v_0 .. v_n-1 (3n)]
    i_mu = 0 if fixed_scale is None else -1

    def solve(g_dir: Array | None) -> tuple[Array, Array, Array, int] | None:
        free_g = g_dir is None
        ng = 3 if free_g else (0 if g_V_fixed is not None else 2)
        c_g = 1 if fixed_scale is None else 0
        c_ba = c_g + ng
        c_v = c_ba + 3
        ncol = c_v + 3 * n
        rows = 6 * m + 3
        A = np.zeros((rows, ncol))
        y = np.zeros(rows)
        wp = 1.0 / (np.sqrt(2.0) * position_sigma_floor)  # dz differences two positions
        wv = 1.0 / velocity_sigma
        g0 = np.zeros(3) if g_dir is None else gravity * g_dir
        basis = _tangent_basis(g_dir) * gravity if (g_dir is not None and ng == 2) else None
        for k, (dt, alpha, beta, Ja, Jb) in enumerate(pre):
            r = 6 * k
            dz = z[k + 1] - z[k]
            rhs_p = R[k] @ alpha + (R[k + 1] - R[k]) @ p_IC + 0.5 * g0 * dt * dt
            rhs_v = R[k] @ beta + g0 * dt
            if fixed_scale is None:
                A[r:r + 3, 0] = dz * wp
            else:
                rhs_p = rhs_p - dz / fixed_scale
            A[r:r + 3, c_v + 3 * k:c_v + 3 * k + 3] = -dt * np.eye(3) * wp
            A[r + 3:r + 6, c_v + 3 * k:c_v + 3 * k + 3] = -np.eye(3) * wv
            A[r + 3:r + 6, c_v + 3 * k + 3:c_v + 3 * k + 6] = np.eye(3) * wv
            if ng == 3:
                A[r:r + 3, c_g:c_g + 3] = -0.5 * dt * dt * np.eye(3) * wp
                A[r + 3:r + 6, c_g:c_g + 3] = -dt * np.eye(3) * wv
            elif ng == 2 and basis is not None:
                A[r:r + 3, c_g:c_g + 2] = -0.5 * dt * dt * basis * wp
                A[r + 3:r + 6, c_g:c_g + 2] = -dt * basis * wv
            A[r:r + 3, c_ba:c_ba + 3] = R[k] @ Ja * wp
            A[r + 3:r + 6, c_ba:c_ba + 3] = R[k] @ Jb * wv
            y[r:r + 3] = rhs_p * wp
            y[r + 3:r + 6] = rhs_v * wv
        A[6 * m:, c_ba:c_ba + 3] = np.eye(3) / accel_bias_prior
        sol, *_ = np.linalg.lstsq(A, y, rcond=None)
        if not np.all(np.isfinite(sol)):
            return None
        return np.asarray(sol, dtype=np.float64), A, np.asarray(A @ sol - y, dtype=np.float64), c_g

    if g_V_fixed is not None:
        g_dir = g_V_fixed / np.linalg.norm(g_V_fixed)
        out = solve(g_dir)
    else:
        out = solve(None)
        if out is None:
            return None
        g_est = out[0][out[3]:out[3] + 3]
        if np.linalg.norm(g_est) < 1e-3:
            return None
        refined = _refine_gravity(solve, g_est / np.linalg.norm(g_est),
                                  lambda o: o[0][o[3]:o[3] + 2])
        if refined is None:
            return None
        g_dir, out = refined
    if out is None:
        return None
    sol, A, res, c_g = out
    cov = _scaled_covariance(A, res)
    if cov is None:
        return None
    if fixed_scale is None:
        mu = float(sol[i_mu])
        if not np.isfinite(mu) or mu <= 0.0:
            return None
        scale, scale_sigma = 1.0 / mu, float(np.sqrt(max(cov[0, 0], 0.0))) / mu**2
    else:
        scale, scale_sigma = fixed_scale, 0.0
    ng = A.shape[1] - 3 * n - 3 - (1 if fixed_scale is None else 0)
    c_ba = c_g + ng
    c_v = c_ba + 3
    b_a = sol[c_ba:c_ba + 3]
    v0 = sol[c_v:c_v + 3]
    pos_res = np.concatenate([res[6 * k:6 * k + 3] for k in range(m)]) * position_sigma_floor
    g_sigma = 0.0
    if ng == 2:  # tangent-space gravity: its unknowns are angles [rad]
        g_sigma = float(np.sqrt(max(cov[c_g, c_g], cov[c_g + 1, c_g + 1], 0.0)))
    return AlignmentResult(scale, scale_sigma, v0, gravity * g_dir, b_a,
                           float(np.sqrt(np.mean(pos_res**2))), n, g_sigma,
                           np.array([p.t_ns for p in poses], dtype=np.int64),
                           sol[c_v:c_v + 3 * n].reshape(n, 3).copy())


def align_vo_observed(imu: list[ImuSample], poses: list[PoseMeasurement], *, q_IC: Array,
                      p_IC: Array, b_g: Array, gravity: float, accel_bias_prior: float,
                      fixed_scale: float | None = None, g_V_fixed: Array | None = None,
                      position_sigma_floor: float = 0.02, velocity_sigma: float = 0.05,
                      keyframe_interval_s: float = 0.0,
                      preintegration_cache: PreintegrationCache | None = None,
                      ) -> AlignmentResult | None:
    """
    Solve the VO-IMU alignment of :func:`align` with the VO displacements as the observations.

    :func:`align` regresses the IMU terms on ``mu dz``: the VO's noisy displacement is a
    regressor, and its noise attenuates mu = 1/lambda (errors in variables: lambda comes out
    too large by about the VO's noise-to-signal variance ratio; +22 % on a rendered car at
    5 m/s, where the VO's 0.5 s second differences err by 64 mm against 138 mm of motion).
    Here lambda multiplies the IMU terms instead, which carry little noise, and the VO
    displacement is what is observed. With u_k = lambda v_k, G = lambda g, B = lambda b_a
    (VO units) the equations stay linear:

        u_k dt + G dt^2/2 - R_k J_a B + lambda (R_k alpha_k + (R_k+1 - R_k) p_IC) = dz_k
        u_k+1 - u_k - G dt + R_k J_b B - lambda R_k beta_k                       = 0

    |g| = gravity by tangent-space refinement (G = lambda gravity g_dir + basis xi), the b_a
    prior as B / lambda; rows weighted by the metric sigmas times lambda (from a first pass).
    Same arguments and result as :func:`align`.
    """
    window = _window(imu, poses, q_IC, b_g, keyframe_interval_s, preintegration_cache)
    if window is None:
        return None
    poses, pre, R, z = window
    n, m = len(poses), len(poses) - 1
    free_scale = fixed_scale is None
    lam_fixed = 1.0 if fixed_scale is None else float(fixed_scale)

    def system(g_dir: Array | None, lam: float) -> tuple[Array, Array, int, int]:
        """Weighted rows (and the b_a prior at ``lam``): A, y, first g column, first B column."""
        ng = 3 if g_dir is None else (0 if g_V_fixed is not None else 2)
        c_g = 1 if free_scale else 0
        c_b = c_g + ng
        c_u = c_b + 3
        A = np.zeros((6 * m + 3, c_u + 3 * n))
        y = np.zeros(6 * m + 3)
        wp = 1.0 / (np.sqrt(2.0) * position_sigma_floor * lam)  # VO units
        wv = 1.0 / (velocity_sigma * lam)
        g0 = np.zeros(3) if g_dir is None else gravity * g_dir
        basis = _tangent_basis(g_dir) * gravity if (g_dir is not None and ng == 2) else None
        for k, (dt, alpha, beta, Ja, Jb) in enumerate(pre):
            r = 6 * k
            imu_p = R[k] @ alpha + (R[k + 1] - R[k]) @ p_IC + 0.5 * g0 * dt * dt
            imu_v = -(R[k] @ beta) - g0 * dt
            y[r:r + 3] = (z[k + 1] - z[k]) * wp
            if free_scale:
                A[r:r + 3, 0] = imu_p * wp
                A[r + 3:r + 6, 0] = imu_v * wv
            else:  # lambda known: its terms go to the observation side
                y[r:r + 3] -= lam_fixed * imu_p * wp
                y[r + 3:r + 6] -= lam_fixed * imu_v * wv
            A[r:r + 3, c_u + 3 * k:c_u + 3 * k + 3] = dt * np.eye(3) * wp
            A[r + 3:r + 6, c_u + 3 * k:c_u + 3 * k + 3] = -np.eye(3) * wv
            A[r + 3:r + 6, c_u + 3 * k + 3:c_u + 3 * k + 6] = np.eye(3) * wv
            if ng == 3:
                A[r:r + 3, c_g:c_g + 3] = 0.5 * dt * dt * np.eye(3) * wp
                A[r + 3:r + 6, c_g:c_g + 3] = -dt * np.eye(3) * wv
            elif ng == 2 and basis is not None:
                A[r:r + 3, c_g:c_g + 2] = 0.5 * dt * dt * basis * wp
                A[r + 3:r + 6, c_g:c_g + 2] = -dt * basis * wv
            A[r:r + 3, c_b:c_b + 3] = -(R[k] @ Ja) * wp
            A[r + 3:r + 6, c_b:c_b + 3] = (R[k] @ Jb) * wv
        A[6 * m:, c_b:c_b + 3] = np.eye(3) / (lam * accel_bias_prior)
        return A, y, c_g, c_b

    def solve(g_dir: Array | None) -> tuple[Array, Array, Array, int, int] | None:
        lam = lam_fixed
        for _ in range(3):  # the weights and the b_a prior depend on lambda
            A, y, c_g, c_b = system(g_dir, lam)
            sol, *_ = np.linalg.lstsq(A, y, rcond=None)
            if not np.all(np.isfinite(sol)):
                return None
            if free_scale:
                if not sol[0] > 0.0:
                    return None
                lam = float(sol[0])
        A, y, c_g, c_b = system(g_dir, lam)
        sol, *_ = np.linalg.lstsq(A, y, rcond=None)
        return np.asarray(sol, dtype=np.float64), A, y, c_g, c_b

    if g_V_fixed is not None:
        g_dir = g_V_fixed / np.linalg.norm(g_V_fixed)
        out = solve(g_dir)
    else:
        out = solve(None)
        if out is None:
            return None
        sol, _, _, c_g, _ = out
        G = sol[c_g:c_g + 3]
        if np.linalg.norm(G) < 1e-9:
            return None
        refined = _refine_gravity(solve, G / np.linalg.norm(G), lambda o: o[0][o[3]:o[3] + 2] / (
            float(o[0][0]) if free_scale else lam_fixed))  # xi = lambda x the tangent step
        if refined is None:
            return None
        g_dir, out = refined
    if out is None:
        return None
    sol, A, y, c_g, c_b = out
    res = A @ sol - y
    cov = _scaled_covariance(A, res)
    if cov is None:
        return None
    lam = float(sol[0]) if free_scale else lam_fixed
    scale_sigma = float(np.sqrt(max(cov[0, 0], 0.0))) if free_scale else 0.0
    ng = c_b - c_g
    c_u = c_b + 3
    pos_res = np.concatenate([res[6 * k:6 * k + 3] for k in range(m)]) * position_sigma_floor
    g_sigma = 0.0
    if ng == 2:  # xi = lambda x the tangent angle [rad]
        g_sigma = float(np.sqrt(max(cov[c_g, c_g], cov[c_g + 1, c_g + 1], 0.0))) / lam
    return AlignmentResult(lam, scale_sigma, sol[c_u:c_u + 3] / lam, gravity * g_dir,
                           sol[c_b:c_b + 3] / lam, float(np.sqrt(np.mean(pos_res**2))), n,
                           g_sigma, np.array([p.t_ns for p in poses], dtype=np.int64),
                           sol[c_u:c_u + 3 * n].reshape(n, 3) / lam)


def world_from_vision(g_V: Array, R_VI0: Array, yaw0: float = 0.0) -> Array:
    """R_WV (3x3): maps gravity g_V to -z of W, yaw chosen so the body x axis at t0 has ``yaw0``."""
    R_tilt = rot_between(g_V, np.array([0.0, 0.0, -1.0]))  # takes V to a gravity-aligned frame
    x_body = R_tilt @ R_VI0[:, 0]
    yaw = float(np.arctan2(x_body[1], x_body[0])) if np.hypot(x_body[0], x_body[1]) > 1e-6 \
        else 0.0
    c, s = np.cos(yaw0 - yaw), np.sin(yaw0 - yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ R_tilt
