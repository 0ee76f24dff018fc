"""
Rotation and pose maths: the one owner of the quaternion convention.

Convention: Hamilton quaternions stored as ``[w, x, y, z]`` (shape (4,)). ``q_AB`` rotates
B-frame vectors into A: ``v_A = R(q_AB) @ v_B``. Rotation vectors ("phi") are axis * angle [rad].
Every function takes and returns plain float64 numpy arrays; batch variants take (N, ...) stacks.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

_EPS = 1e-10


def skew(v: Array) -> Array:
    """Return the 3x3 skew-symmetric matrix ``[v]x`` with ``[v]x @ u = v x u``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_normalize(q: Array) -> Array:
    """Return ``q`` scaled to unit norm with a non-negative scalar part."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < _EPS:
        raise ValueError(f"cannot normalise quaternion {q}")
    q = q / n
    return q if q[0] >= 0.0 else -q


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product ``a ⊗ b`` of two [w, x, y, z] quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: Array) -> Array:
    """Inverse of a unit quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_to_rot(q: Array) -> Array:
    """3x3 rotation matrix of a unit [w, x, y, z] quaternion."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: Array) -> Array:
    """Convert a 3x3 rotation matrix to a unit [w, x, y, z] quaternion, w >= 0 (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s,
                      (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s,
                      (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s,
                      (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    return quat_normalize(q)


def quat_exp(phi: Array) -> Array:
    """Quaternion of the rotation vector ``phi`` (3,) [rad]: ``Exp(phi)``."""
    phi = np.asarray(phi, dtype=np.float64)
    angle = float(np.linalg.norm(phi))
    if angle < 1e-8:
        q = np.array([1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]])
        return q / np.linalg.norm(q)
    axis = phi / angle
    half = 0.5 * angle
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def quat_log(q: Array) -> Array:
    """Rotation vector (3,) [rad] of a unit quaternion, angle in [0, pi]."""
    q = quat_normalize(q)
    v = q[1:]
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return 2.0 * v
    angle = 2.0 * np.arctan2(n, q[0])
    return angle * v / n


def so3_exp(phi: Array) -> Array:
    """Rotation matrix ``Exp(phi)`` of a rotation vector (3,) [rad] (Rodrigues)."""
    phi = np.asarray(phi, dtype=np.float64)
    angle = math.sqrt(float(phi.dot(phi)))  # what np.linalg.norm computes, without its checks
    K = skew(phi)
    if angle < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return (np.eye(3) + np.sin(angle) / angle * K
            + (1.0 - np.cos(angle)) / angle**2 * K @ K)


def so3_exp_batch(phi: Array) -> Array:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) [rad] (Rodrigues, vectorised)."""
    phi = np.asarray(phi, dtype=np.float64).reshape(-1, 3)
    th2 = np.einsum("ni,ni->n", phi, phi)
    th = np.sqrt(th2)
    small = th < 1e-4
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    K = np.zeros((len(phi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    return np.asarray(np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K))


def so3_left_jacobian(phi: Array) -> Array:
    """
    Left Jacobian J_l (3x3) of SO(3) at the rotation vector ``phi`` (3,) [rad].

    ``Exp(phi + d) = Exp(J_l(phi) d) Exp(phi)`` to first order in ``d``.
    """
    th = float(np.linalg.norm(phi))
    K = skew(phi)
    if th < 1e-8:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1.0 - math.cos(th)) / th**2 * K
            + (th - math.sin(th)) / th**3 * (K @ K))


def so3_log(R: Array) -> Array:
    """Rotation vector (3,) [rad] of a rotation matrix."""
    return quat_log(rot_to_quat(R))


def so3_log_batch(R: Array) -> Array:
    """Rotation vectors (N, 3) [rad] of rotation matrices (N, 3, 3) (near pi: one by one)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    c = np.clip((np.einsum("qii->q", R) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    small = th < 1e-4
    f = np.where(small, 0.5 + th**2 / 12.0, th / (2.0 * np.sin(np.where(small, 1.0, th))))
    r = f[:, None] * v
    for q in np.nonzero(th > np.pi - 1e-3)[0]:
        r[q] = so3_log(R[q])
    return np.asarray(r)


def small_angle_error(q_a: Array, q_b: Array) -> Array:
    """Global (left) rotation error ``Log(q_a ⊗ q_b⁻¹)`` (3,) [rad], in the outer frame."""
    return quat_log(quat_multiply(q_a, quat_conjugate(q_b)))


def quat_slerp(q0: Array, q1: Array, alpha: float) -> Array:
    """Spherical interpolation from ``q0`` (alpha = 0) to ``q1`` (alpha = 1)."""
    d = quat_multiply(quat_conjugate(q0), q1)
    if d[0] < 0.0:
        d = -d
    return quat_normalize(quat_multiply(q0, quat_exp(alpha * quat_log(d))))


def quats_to_rots(qs: Array) -> Array:
    """(N, 3, 3) rotation matrices of (N, 4) [w, x, y, z] quaternions."""
    qs = np.asarray(qs, dtype=np.float64)
    qs = qs / np.linalg.norm(qs, axis=1, keepdims=True)
    w, x, y, z = qs[:, 0], qs[:, 1], qs[:, 2], qs[:, 3]
    R = np.empty((qs.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_between(a: Array, b: Array) -> Array:
    """Smallest rotation R (3x3) with ``R @ a/|a| = b/|b|``."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0.0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return so3_exp(np.pi * perp / np.linalg.norm(perp))
    return so3_exp(v / s * np.arctan2(s, c))
