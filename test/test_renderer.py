"""Renderer geometry: a known 3-D point lands where the pinhole model says; occlusion order."""

from __future__ import annotations

import numpy as np

from vio_ros.core.sim.renderer import PinholeCamera, Plane, procedural_texture, render


def wall(z: float, value: int, size: float = 40.0, texels: int = 400) -> Plane:
    """Make a fronto-parallel wall at depth z (camera at the origin looking along +z)."""
    tex = np.full((texels, texels), value, dtype=np.uint8)
    return Plane(origin=np.array([-size / 2, -size / 2, z]), u=np.array([1.0, 0, 0]),
                 v=np.array([0, 1.0, 0]), size=(size, size), texture=tex, tile_m=10.0)


def test_a_textured_dot_projects_where_the_pinhole_model_says() -> None:
    cam = PinholeCamera()
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(30):
        pl = wall(float(rng.uniform(5, 30)), 0)
        # a bright texel at plane coordinates (a, b)
        k = rng.integers(50, 350, 2)
        pl.texture[k[1], k[0]] = 255
        a, b = (k + 0.5) * pl.size[0] / 400
        p_W = pl.point(a, b)
        R = np.eye(3)
        img = render([pl], R, np.zeros(3), cam)
        uv = cam.project(p_W[None, :])[0]
        if not (5 < uv[0] < cam.width - 5 and 5 < uv[1] < cam.height - 5):
            continue
        ys, xs = np.nonzero(img > 0)
        w = img[ys, xs].astype(float)
        centroid = np.array([np.sum(xs * w), np.sum(ys * w)]) / np.sum(w)
        assert np.linalg.norm(centroid - uv) < 1.0, (centroid, uv)
        checked += 1
    assert checked >= 5


def test_near_planes_hide_far_ones_and_tiles_behind_are_skipped() -> None:
    cam = PinholeCamera()
    img = render([wall(20.0, 50), wall(10.0, 200, size=4.0, texels=40)], np.eye(3),
                 np.zeros(3), cam)
    assert img[300, 404] == 200  # the near wall in the centre
    assert img[20, 20] == 50  # the far wall around it
    behind = render([wall(-5.0, 255)], np.eye(3), np.zeros(3), cam)
    assert behind.max() == 0


def test_procedural_texture_has_corners() -> None:
    import cv2

    tex = procedural_texture(3, (480, 640))
    kp = cv2.ORB_create(500).detect(tex, None)  # type: ignore[attr-defined]
    assert len(kp) > 200


def test_tiled_texture_keeps_the_density() -> None:
    from vio_ros.core.sim.renderer import tiled_texture

    tex = procedural_texture(1, (100, 100))
    big = tiled_texture(tex, (200.0, 10.0), 0.05)
    assert big.shape == (200, 4000)
    np.testing.assert_array_equal(big[:100, 100:200], tex)


def test_street_world_along_a_drive_is_seamless_and_textured() -> None:
    import cv2

    from vio_ros.core.geometry import quat_to_rot
    from vio_ros.core.sim.imu_synth import R_CB_KITTI, builtin_drive
    from vio_ros.core.sim.world import planes_near, street_world

    body = builtin_drive(40.0, 20.0, seed=0)
    planes = street_world(body)
    cam = PinholeCamera()
    orb = cv2.ORB_create(1000)  # type: ignore[attr-defined]
    previous = None
    for i in (100, 300, 500, 600):  # (not the last 5 s: the street ends there)
        R_WB = quat_to_rot(body.q[i])
        img = render(planes_near(planes, body.p[i], 80.0), R_WB @ R_CB_KITTI.T, body.p[i], cam)
        lower = img[cam.height // 2 + 20:]  # the road: no black seams between pieces
        assert (lower == 0).mean() < 0.01
        assert (img == 0).mean() < 0.35  # only the sky is empty
        assert len(orb.detect(img, None)) > 300
        if previous is not None:
            assert np.abs(img.astype(int) - previous).mean() > 5
        previous = img.astype(int)
