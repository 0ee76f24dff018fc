"""Quaternion / SO(3) helpers: round trips and conventions (property style, seeded)."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_slerp_takes_the_short_way_whatever_the_quaternions_sign() -> None:
    """The same rotation as q or -q: a 20 deg turn's midpoint is 10 deg from both ends."""
    q0 = g.quat_exp(np.array([0.3, -0.2, 0.1]))
    q1 = g.quat_multiply(q0, g.quat_exp(np.radians([0.0, 0.0, 20.0])))
    for end in (q1, -q1):
        mid = g.quat_slerp(q0, end, 0.5)
        assert np.linalg.norm(g.small_angle_error(mid, q0)) == pytest.approx(np.radians(10.0))


def test_batch_so3_matches_the_single_versions_small_large_and_near_pi() -> None:
    phis = [np.array([1e-7, -2e-7, 3e-8]), np.array([3e-5, 1e-5, -2e-5]),
            np.array([0.4, -1.0, 0.3])]
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    phis += [axis * (np.pi - 1e-4), axis * (np.pi - 1e-6)]
    R = g.so3_exp_batch(np.array(phis))
    for k, phi in enumerate(phis):
        np.testing.assert_allclose(R[k], g.so3_exp(phi), atol=1e-14)
    back = g.so3_log_batch(R)
    for k, phi in enumerate(phis):
        np.testing.assert_allclose(back[k], phi, atol=1e-9)
    # tiny rotations: Exp's first-order term is exact to the angle squared
    np.testing.assert_allclose(g.quat_log(g.quat_exp(phis[0])), phis[0], rtol=1e-9)


def test_interpolation_is_linear_and_refuses_outside_its_span() -> None:
    from vio_ros.core.trajectory import Trajectory

    q = np.array([g.quat_exp(np.array([0.0, 0.0, a])) for a in (0.0, 0.2, 0.4)])
    tr = Trajectory(np.array([0, 10, 20]), np.array([[0.0, 0, 0], [1, 0, 0], [1, 2, 0]]), q)
    at = tr.interpolate(np.array([0, 5, 10, 15, 20]))
    np.testing.assert_allclose(at.p, np.array([[0.0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 1, 0],
                                              [1, 2, 0]]))
    np.testing.assert_allclose(g.quat_log(at.q[3]), [0.0, 0.0, 0.3], atol=1e-12)
    for bad in ([-1], [21]):
        with pytest.raises(ValueError, match="outside"):
            tr.interpolate(np.array(bad))
