"""
Local bundle adjustment: keyframe poses and map points.

Residuals are ideal-pixel reprojection errors (2 per observation) with a Huber loss. Poses are
``T_CV`` (world-to-camera: ``p_C = R_CV p_V + t_CV``) parametrised by a left rotation increment
``R_CV = Exp(dtheta) R_CV0`` and the translation; the Jacobian is analytic and sparse.

Optionally, relative-rotation priors between keyframes (the gyro's rotation between them, its
bias removed) add ``w |Log(R_Ci V R_Cj V^T G_ij^T)|^2 / 2`` to the cost, ``w = 1 / sigma^2`` in the
pixel cost's units (one pixel of reprojection noise per ``sigma`` radians): they hold the
window's rotations, hence the VO frame's tilt, where the images alone leave them drifting.

Two solvers minimise the same cost (the scipy reference without rotation priors):

- :func:`solve`: Levenberg-Marquardt on the normal equations with the points eliminated by the
  Schur complement (3x3 point blocks inverted in one vectorised step, a dense reduced camera
  system). This is what the VO runs: ~0.7 ms per iteration for 6 keyframes and 400 points on
  the 2-core machine (the reduced camera system is one matrix product: W_p^T stacked point
  under point; every point turned by every keyframe in one product; per-point sums by one
  bincount).
- :func:`solve_scipy`: scipy ``least_squares`` (TRF, Huber loss) with the same analytic sparse
  Jacobian. Kept as the reference the tests compare against. Measured on the rendered drive it
  takes ~70 ms per local BA with an exact LSMR inner solve; capping LSMR at 10-30 iterations
  (~22 ms) leaves the steps inexact and the map's scale drifted by up to 50 % over 190 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from vio_ros.core.geometry import so3_exp, so3_exp_batch, so3_log_batch
from vio_ros.core.vo.arrays import unique_ints

Array = NDArray[Any]  # float arrays and integer index arrays alike


@dataclass
class BaProblem:
    """
    One local BA problem.

    ``R_CV`` (K, 3, 3), ``t_CV`` (K, 3): keyframe poses; ``fixed`` (K,) bool: held constant.
    ``points`` (P, 3) in V. ``obs_kf`` (M,), ``obs_pt`` (M,): which keyframe saw which point;
    ``obs_uv`` (M, 2): where (ideal pixels). ``K``: intrinsics (3x3). ``fixed_points`` (P,) bool
    or None: points held constant (:func:`solve` only; they still constrain the poses).
    ``rot_priors`` or None (:func:`solve` only): relative-rotation priors, see
    :class:`RotationPriors`.
    """

    R_CV: Array
    t_CV: Array
    fixed: Array
    points: Array
    obs_kf: Array
    obs_pt: Array
    obs_uv: Array
    K: Array
    fixed_points: Array | None = None
    rot_priors: RotationPriors | None = None


@dataclass
class RotationPriors:
    """
    Priors on keyframe-pair rotations: ``R_{C_i C_j}`` = ``R[q]`` for ``i[q]``, ``j[q]``.

    ``i``, ``j`` (Q,): keyframe indices of the problem; ``R`` (Q, 3, 3): the measured rotation of
    camera j in camera i (``R_CV[i] R_CV[j]^T`` when exact); ``w`` (Q,): weights [px^2/rad^2].
    """

    i: Array
    j: Array
    R: Array
    w: Array


PriorTerms = tuple[float, Array, Array, Array]  # cost, residuals, d r / d dtheta_i, _j


def _prior_terms(R: Array, pr: RotationPriors) -> PriorTerms:
    """
    Rotation priors' cost, residuals r (Q, 3) [rad] and Jacobians d r / d dtheta_i, _j (Q, 3, 3).

    r = Log(M G^T), M = R_i R_j^T; with left increments M -> Exp(d_i) M Exp(-d_j), so
    d r = J_l^-1(r) (d_i - M d_j) (J_l^-1 to second order).
    """
    M = R[pr.i] @ _tt(R[pr.j])
    r = so3_log_batch(M @ _tt(pr.R))
    S = _skew_batch(r)
    Jinv = np.eye(3) - 0.5 * S + (S @ S) / 12.0
    cost = 0.5 * float(np.sum(pr.w * np.sum(r * r, axis=1)))
    return cost, r, Jinv, -(Jinv @ M)


def _total_cost(R: Array, r: Array, huber_px: float,
                pr: RotationPriors | None) -> tuple[float, PriorTerms | None]:
    """Huber reprojection cost plus the rotation priors' cost; the priors' terms (or None)."""
    if pr is None:
        return _huber_cost(r, huber_px), None
    terms = _prior_terms(R, pr)
    return _huber_cost(r, huber_px) + terms[0], terms


@dataclass
class BaResult:
    """Refined poses and points, per-observation reprojection error [px], evaluations used."""

    R_CV: Array
    t_CV: Array
    points: Array
    errors: Array
    evaluations: int


def _skew_batch(v: Array) -> Array:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1),
                     np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def _tt(a: Array) -> Array:
    """Batched transpose (M, i, j) -> (M, j, i)."""
    return np.swapaxes(a, 1, 2)


def _mv(a: Array, v: Array) -> Array:
    """Batched matrix-vector product (M, i, j) x (M, j) -> (M, i)."""
    return np.asarray((a @ v[:, :, None])[:, :, 0])


def _turned(R: Array, X: Array) -> Array:
    """
    Every point turned by every rotation: (P, K, 3) = R[k] X[p], for R (K, 3, 3), X (P, 3).

    One matrix product, (P, 3) x (3, 3 K): for a window of a few keyframes that is cheaper than
    a product per keyframe over gathered points (observations then pick theirs).
    """
    return (X @ R.transpose(2, 0, 1).reshape(3, -1)).reshape(len(X), len(R), 3)


def reprojection_errors(R_CV: Array, t_CV: Array, points: Array, obs_kf: Array, obs_pt: Array,
                        obs_uv: Array, K: Array) -> Array:
    """Reprojection error norm [px] (M,) of every observation."""
    p_C = _turned(R_CV, points)[obs_pt, obs_kf] + t_CV[obs_kf]
    z = np.where(np.abs(p_C[:, 2]) < 1e-9, 1e-9, p_C[:, 2])
    uv = np.column_stack([K[0, 0] * p_C[:, 0] / z + K[0, 2], K[1, 1] * p_C[:, 1] / z + K[1, 2]])
    err = np.linalg.norm(uv - obs_uv, axis=1)
    return np.where(p_C[:, 2] > 0, err, np.inf)


def _by_keyframe(obs_kf: Array, n_kf: int) -> list[tuple[int, Array]]:
    """Return (keyframe, its observation indices) for every keyframe that has observations."""
    order = np.argsort(obs_kf, kind="stable")
    bounds = np.searchsorted(obs_kf[order], np.arange(n_kf + 1))
    return [(k, order[bounds[k]:bounds[k + 1]]) for k in range(n_kf) if bounds[k + 1] > bounds[k]]


def _rotate(R: Array, X: Array, pb: BaProblem) -> Array:
    """R_CV X of every observation (M, 3)."""
    return _turned(R, X)[pb.obs_pt, pb.obs_kf]


def _project(R: Array, t: Array, X: Array, pb: BaProblem) -> tuple[Array, Array, Array]:
    """Camera points (M, 3), their rotated world points R X (M, 3), residuals (M, 2) [px]."""
    RX = _rotate(R, X, pb)
    p_C = RX + t[pb.obs_kf]
    z = np.maximum(p_C[:, 2], 1e-6)
    r = np.column_stack([pb.K[0, 0] * p_C[:, 0] / z + pb.K[0, 2] - pb.obs_uv[:, 0],
                         pb.K[1, 1] * p_C[:, 1] / z + pb.K[1, 2] - pb.obs_uv[:, 1]])
    return p_C, RX, r


def _projection_terms(K: Array, p_C: Array) -> tuple[Array, Array, Array, Array]:
    """
    Return the non-zero entries of d uv / d p_C = [[a, 0, b], [0, c, d]], each (M,).

    a = fx / z, b = -fx x / z^2, c = fy / z, d = -fy y / z^2 (z floored at 1e-6).
    """
    iz = 1.0 / np.maximum(p_C[:, 2], 1e-6)
    a, c = K[0, 0] * iz, K[1, 1] * iz
    return a, -a * p_C[:, 0] * iz, c, -c * p_C[:, 1] * iz


def pose_jacobian(K: Array, RX: Array, p_C: Array) -> tuple[Array, Array]:
    """
    Pixel Jacobians of points seen by a pose T_CV.

    ``RX`` (M, 3) = R_CV X, ``p_C`` (M, 3) = RX + t_CV. Returns d uv / d (dtheta, t) (M, 2, 6)
    for the left rotation increment, and d uv / d p_C (M, 2, 3).
    """
    J = _pose_jacobian(RX, *_projection_terms(K, p_C))
    return J, J[:, :, 3:]


def _pose_jacobian(RX: Array, a: Array, b: Array, c: Array, d: Array) -> Array:
    """
    Return d uv / d (dtheta, t) (M, 2, 6) from the entries of A = d uv / d p_C.

    The rotation block is -A [RX]x, written out row by row: (RX x a_row) for each row of A; the
    translation block is A.
    """
    v0, v1, v2 = RX[:, 0], RX[:, 1], RX[:, 2]
    J = np.zeros((len(RX), 2, 6))
    J[:, 0, 0] = v1 * b
    J[:, 0, 1] = v2 * a - v0 * b
    J[:, 0, 2] = -v1 * a
    J[:, 1, 0] = v1 * d - v2 * c
    J[:, 1, 1] = -v0 * d
    J[:, 1, 2] = v0 * c
    J[:, 0, 3] = a
    J[:, 0, 5] = b
    J[:, 1, 4] = c
    J[:, 1, 5] = d
    return J


def _jacobians(R: Array, RX: Array, p_C: Array, pb: BaProblem) -> tuple[Array, Array]:
    """Return the residual Jacobians: pose (dtheta, t) (M, 2, 6) and point X (M, 2, 3)."""
    a, b, c, d = _projection_terms(pb.K, p_C)
    Rk = R[pb.obs_kf]
    J_pt = np.empty((len(p_C), 2, 3))  # A R_CV: its two rows from R's rows
    J_pt[:, 0] = a[:, None] * Rk[:, 0] + b[:, None] * Rk[:, 2]
    J_pt[:, 1] = c[:, None] * Rk[:, 1] + d[:, None] * Rk[:, 2]
    return _pose_jacobian(RX, a, b, c, d), J_pt


def _huber_cost(r: Array, k: float) -> float:
    n = np.linalg.norm(r, axis=1)
    return float(np.sum(np.where(n <= k, 0.5 * n**2, k * n - 0.5 * k**2)))


def _apply(R: Array, t: Array, X: Array, free: Array, dp: Array,
           dx: Array) -> tuple[Array, Array, Array]:
    """Return the poses and points moved by a step: ``dp`` (6 F,) on the ``free`` poses, ``dx``."""
    R2, t2 = R.copy(), t.copy()
    d = dp.reshape(-1, 6)
    R2[free] = so3_exp_batch(d[:, :3]) @ R[free]
    t2[free] = t[free] + d[:, 3:]
    return R2, t2, X + dx.reshape(-1, 3)


class _BinSums:
    """
    Sums of rows (M, C) into ``n`` bins by ``index`` (M,), in row order within each bin.

    One ``np.bincount`` over the flattened rows: each bin's values are added in the order of
    the rows, as a product with a 0/1 CSR matrix would add them, without building one.
    """

    def __init__(self, index: Array, n: int, cols: int) -> None:
        self.flat = (index[:, None] * cols + np.arange(cols)).ravel()
        self.n, self.cols = n, cols

    def __call__(self, values: Array) -> Array:
        """Return the bins' sums (n, C) of ``values`` (M, C)."""
        sums = np.bincount(self.flat, values.ravel(), self.n * self.cols)
        return sums.reshape(self.n, self.cols)


# the upper triangle of a symmetric 3x3 block (row-major order) and where each entry of the
# full block comes from among those six
_UPPER3_I = np.array([0, 0, 0, 1, 1, 2])
_UPPER3_K = np.array([0, 1, 2, 1, 2, 2])
_FULL3 = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _point_normal_equations(J_pt: Array, w: Array, r: Array,
                            to_pt: _BinSums) -> tuple[Array, Array]:
    """
    Per point: V = sum J^T w J (P, 3, 3) and g = sum J^T w r (P, 3) over its observations.

    ``J_pt`` (M, 2, 3), ``w`` (M,) Huber weights, ``r`` (M, 2) residuals [px]; the six distinct
    entries of each symmetric block and g summed in one pass (``to_pt``: by point, 9 columns).
    """
    Jw = J_pt * w[:, None, None]
    cols = np.empty((len(w), 9))
    cols[:, :6] = (Jw[:, 0, _UPPER3_I] * J_pt[:, 0, _UPPER3_K]
                   + Jw[:, 1, _UPPER3_I] * J_pt[:, 1, _UPPER3_K])
    cols[:, 6:] = Jw[:, 0] * r[:, 0:1] + Jw[:, 1] * r[:, 1:2]
    sums = to_pt(cols)
    return sums[:, _FULL3].reshape(-1, 3, 3), sums[:, 6:]


def _inv_sym3(V: Array) -> Array:
    """
    Inverses (N, 3, 3) of symmetric 3x3 matrices (N, 3, 3) by their cofactors.

    One vectorised step (np.linalg.inv runs LAPACK once per matrix). Only the upper triangle
    is read; a singular matrix gives non-finite entries, as a point with no depth information
    would (its block is then useless either way: V gets 1e-9 on the diagonal).
    """
    a, b, c = V[:, 0, 0], V[:, 0, 1], V[:, 0, 2]
    d, e, f = V[:, 1, 1], V[:, 1, 2], V[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    inv_det = 1.0 / (a * A + b * B + c * C)
    out = np.empty_like(V)
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = A * inv_det, B * inv_det, C * inv_det
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = out[:, 0, 1], D * inv_det, E * inv_det
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = out[:, 0, 2], out[:, 1, 2], F * inv_det
    return out


def solve(problem: BaProblem, max_iterations: int, huber_px: float = 1.5,
          cost_tolerance: float = 1e-6) -> BaResult:
    """
    Refine the free poses and all points by Schur-complement Levenberg-Marquardt.

    The point-pose blocks are gathered per point as W_p^T (3, 6 F) over the F free keyframes
    (zeros where unseen), stacked point under point into one (3 P, 6 F) matrix, so the reduced
    camera system S = U - sum_p W_p V_p^-1 W_p^T and its right-hand side are one matrix product
    each. It stops after ``max_iterations`` steps, or at the first accepted step that lowers the
    cost by less than ``cost_tolerance`` of it.
    """
    pb = problem
    free = np.nonzero(np.logical_not(pb.fixed))[0]
    slot = -np.ones(len(pb.fixed), dtype=np.int64)
    slot[free] = np.arange(len(free))
    nf, npt = len(free), len(pb.points)
    obs_slot = slot[pb.obs_kf]
    to_pt = _BinSums(pb.obs_pt, npt, 9)
    free_obs = np.nonzero(obs_slot >= 0)[0]
    fo_pt, fo_slot = pb.obs_pt[free_obs], obs_slot[free_obs]
    # each free keyframe's observations: its U and gp are one product over them
    slot_obs = [(int(slot[k]), idx) for k, idx in _by_keyframe(pb.obs_kf, len(pb.fixed))
                if slot[k] >= 0]
    # (point, free keyframe) cells: a point seen once per keyframe (as LocalMap builds it)
    # fills each cell once, a scatter; else the cell's blocks are summed
    cells = fo_pt * nf + fo_slot
    to_cell = None if len(unique_ints(cells)) == len(cells) else _BinSums(cells, npt * nf, 18)
    R, t, X = pb.R_CV.copy(), pb.t_CV.copy(), pb.points.copy()
    p_C, RX, r = _project(R, t, X, pb)
    pr = pb.rot_priors
    if pr is not None:  # only the priors on a free pose move anything (the rest: a constant)
        on = (slot[pr.i] >= 0) | (slot[pr.j] >= 0)
        pr = RotationPriors(pr.i[on], pr.j[on], pr.R[on], pr.w[on]) if np.any(on) else None
    cost, terms = _total_cost(R, r, huber_px, pr)
    eye3, eye6, diag = np.eye(3), np.eye(6), np.arange(nf)
    mu = 1e-3
    it = 0
    while it < max_iterations:
        it += 1
        J_pose, J_pt = _jacobians(R, RX, p_C, pb)
        n = np.linalg.norm(r, axis=1)
        w = np.where(n <= huber_px, 1.0, huber_px / np.maximum(n, 1e-12))
        V, gx = _point_normal_equations(J_pt, w, r, to_pt)
        if pb.fixed_points is not None:  # an overwhelming prior: no step, no coupling (V^-1 ~ 0)
            V[pb.fixed_points] += 1e12 * eye3
        V_d = V + mu * np.einsum("nii->ni", V)[:, :, None] * eye3 + 1e-9 * eye3
        V_inv = _inv_sym3(V_d)
        if nf:
            Jp_w_all = J_pose * w[:, None, None]
            U, gp = np.zeros((nf, 6, 6)), np.zeros((nf, 6))
            for k, idx in slot_obs:
                A = Jp_w_all[idx].reshape(-1, 6)  # (2 m, 6): both rows of every observation
                U[k] = A.T @ J_pose[idx].reshape(-1, 6)
                gp[k] = A.T @ r[idx].ravel()
            S_full = np.zeros((6 * nf, 6 * nf))
            if pr is not None and terms is not None:
                _add_priors(terms, pr, slot, U, gp, S_full)
            # each free observation's W^T = J_pt^T w J_pose (3, 6), its two rows added
            Jf, Jwf = J_pt[free_obs], Jp_w_all[free_obs]
            blocks = Jf[:, 0, :, None] * Jwf[:, 0, None, :] + Jf[:, 1, :, None] * Jwf[:, 1, None, :]
            if to_cell is None:
                WT = np.zeros((npt, 3, nf, 6))
                WT[fo_pt, :, fo_slot, :] = blocks
            else:
                WT = to_cell(blocks.reshape(-1, 18)).reshape(npt, nf, 3, 6).transpose(0, 2, 1, 3)
            WT3 = np.ascontiguousarray(WT).reshape(npt, 3, 6 * nf)
            WT2 = WT3.reshape(3 * npt, 6 * nf)
            YT = (V_inv @ WT3).reshape(3 * npt, 6 * nf)  # V_p^-1 W_p^T, point under point
            S_full -= WT2.T @ YT
            S4 = S_full.reshape(nf, 6, nf, 6)  # a view: its diagonal blocks are S's
            damped = mu * np.einsum("kii->ki", U)[:, :, None] * eye6
            S4[diag, :, diag, :] += U + damped + 1e-9 * eye6
            b = YT.T @ gx.ravel() - gp.ravel()
            try:
                dp = np.linalg.solve(S_full, b)
            except np.linalg.LinAlgError:
                break
            dx = _mv(V_inv, -gx - (WT2 @ dp).reshape(npt, 3))
        else:
            dp = np.zeros(0)
            dx = _mv(V_inv, -gx)
        if pb.fixed_points is not None:
            dx[pb.fixed_points] = 0.0
        R2, t2, X2 = _apply(R, t, X, free, dp, dx)
        p_C2, RX2, r2 = _project(R2, t2, X2, pb)
        cost2, terms2 = _total_cost(R2, r2, huber_px, pr)
        if np.isfinite(cost2) and cost2 < cost:
            done = cost - cost2 < cost_tolerance * cost
            R, t, X, p_C, RX, r, cost, terms = R2, t2, X2, p_C2, RX2, r2, cost2, terms2
            mu = max(mu / 3.0, 1e-7)
            if done:
                break
        else:
            mu *= 4.0
            if mu > 1e4:
                break
    err = reprojection_errors(R, t, X, pb.obs_kf, pb.obs_pt, pb.obs_uv, pb.K)
    return BaResult(R, t, X, err, it)


def _add_priors(terms: PriorTerms, pr: RotationPriors, slot: Array, U: Array, gp: Array,
                S_off: Array) -> None:
    """
    Add the rotation priors' normal equations (``terms``: :func:`_prior_terms`'s) in place.

    U (F, 6, 6) and gp (F, 6) per free slot, and the blocks between two free slots into
    ``S_off`` (6 F, 6 F).
    """
    _, r, J_i, J_j = terms
    w = pr.w[:, None, None]
    for idx, J in ((pr.i, J_i), (pr.j, J_j)):
        JtW = _tt(J) * w
        H, g = JtW @ J, _mv(JtW, r)
        a = slot[idx]
        for q in np.nonzero(a >= 0)[0]:
            U[a[q], :3, :3] += H[q]
            gp[a[q], :3] += g[q]
    cross = (_tt(J_i) * w) @ J_j
    a, b = slot[pr.i], slot[pr.j]
    for q in np.nonzero((a >= 0) & (b >= 0))[0]:
        S_off[6 * a[q]:6 * a[q] + 3, 6 * b[q]:6 * b[q] + 3] += cross[q]
        S_off[6 * b[q]:6 * b[q] + 3, 6 * a[q]:6 * a[q] + 3] += cross[q].T


def solve_scipy(problem: BaProblem, max_evaluations: int = 50,
                huber_px: float = 1.5) -> BaResult:
    """Minimise the same cost with scipy ``least_squares`` (TRF, sparse Jacobian, LSMR)."""
    pb = problem
    free = np.nonzero(np.logical_not(pb.fixed))[0]
    pose_col = -np.ones(len(pb.fixed), dtype=np.int64)
    pose_col[free] = np.arange(len(free)) * 6
    n_pose, n_pts, m = 6 * len(free), len(pb.points), len(pb.obs_kf)

    def unpack(x: Array) -> tuple[Array, Array, Array]:
        R = pb.R_CV.copy()
        t = pb.t_CV.copy()
        for i, k in enumerate(free):
            R[k] = so3_exp(x[6 * i:6 * i + 3]) @ pb.R_CV[k]
            t[k] = x[6 * i + 3:6 * i + 6]
        return R, t, x[n_pose:].reshape(n_pts, 3)

    def fun(x: Array) -> Array:
        R, t, X = unpack(x)
        return _project(R, t, X, pb)[2].ravel()

    obs_free = pose_col[pb.obs_kf] >= 0
    rows, cols = [], []
    for d in range(2):
        r = np.arange(m) * 2 + d
        rows += [np.repeat(r[obs_free], 6), np.repeat(r, 3)]
        cols += [(pose_col[pb.obs_kf][obs_free][:, None] + np.arange(6)).ravel(),
                 (n_pose + 3 * pb.obs_pt[:, None] + np.arange(3)).ravel()]
    rr, cc = np.concatenate(rows), np.concatenate(cols)

    def jac(x: Array) -> csr_matrix:
        R, t, X = unpack(x)
        p_C, RX, _ = _project(R, t, X, pb)
        J_pose, J_pt = _jacobians(R, RX, p_C, pb)
        data = []
        for d in range(2):
            data += [J_pose[obs_free, d, :].ravel(), J_pt[:, d, :].ravel()]
        return csr_matrix((np.concatenate(data), (rr, cc)), shape=(2 * m, n_pose + 3 * n_pts))

    x0 = np.concatenate([np.concatenate([np.zeros(3), pb.t_CV[k]]) for k in free]
                        + [pb.points.ravel()])
    sol = least_squares(fun, x0, jac=jac, method="trf", loss="huber", f_scale=huber_px,
                        max_nfev=max_evaluations, x_scale="jac", tr_solver="lsmr")
    R, t, X = unpack(sol.x)
    err = reprojection_errors(R, t, X, pb.obs_kf, pb.obs_pt, pb.obs_uv, pb.K)
    return BaResult(R, t, X.copy(), err, int(sol.nfev))
