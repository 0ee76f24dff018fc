"""Quaternion / SO(3) helpers: round trips and conventions (property style, seeded)."""

from __future__ import annotations

import numpy as np

from vio_ros.core import geometry as g

RNG = np.random.default_rng(42)


def random_quats(n: int) -> list[np.ndarray]:
    return [g.quat_normalize(RNG.normal(size=4)) for _ in range(n)]


def test_quat_rot_round_trip() -> None:
    for q in random_quats(50):
        np.testing.assert_allclose(g.rot_to_quat(g.quat_to_rot(q)), q, atol=1e-12)


def test_hamilton_product_matches_matrix_product() -> None:
    for a, b in zip(random_quats(20), random_quats(20)):
        np.testing.assert_allclose(g.quat_to_rot(g.quat_multiply(a, b)),
                                   g.quat_to_rot(a) @ g.quat_to_rot(b), atol=1e-12)


def test_exp_log_round_trip_and_rodrigues() -> None:
    for _ in range(50):
        axis = RNG.normal(size=3)
        phi = axis / np.linalg.norm(axis) * RNG.uniform(0.0, 3.1)  # angle < pi
        np.testing.assert_allclose(g.quat_log(g.quat_exp(phi)), phi, atol=1e-10)
        np.testing.assert_allclose(g.quat_to_rot(g.quat_exp(phi)), g.so3_exp(phi), atol=1e-12)
        np.testing.assert_allclose(g.so3_log(g.so3_exp(phi)), phi, atol=1e-9)


def test_rotation_convention_q_AB_maps_B_to_A() -> None:
    q_AB = g.quat_exp(np.array([0.0, 0.0, np.pi / 2]))  # B is A yawed +90 deg
    np.testing.assert_allclose(g.quat_to_rot(q_AB) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                               atol=1e-12)


def test_skew_is_cross_product() -> None:
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b))


def test_slerp_endpoints_and_midpoint() -> None:
    q0, q1 = random_quats(2)
    np.testing.assert_allclose(g.quat_slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(g.quat_slerp(q0, q1, 1.0), g.quat_normalize(q1), atol=1e-9)
    mid = g.quat_slerp(q0, q1, 0.5)
    a = np.linalg.norm(g.small_angle_error(mid, q0))
    b = np.linalg.norm(g.small_angle_error(q1, mid))
    assert abs(a - b) < 1e-9


def test_rot_between_maps_vectors() -> None:
    for _ in range(20):
        a, b = RNG.normal(size=3), RNG.normal(size=3)
        R = g.rot_between(a, b)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b),
                                   atol=1e-9)
    R = g.rot_between(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))
    np.testing.assert_allclose(R @ [0, 0, 1.0], [0, 0, -1.0], atol=1e-9)
