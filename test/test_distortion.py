"""Distortion models: equidistant (fisheye) and radial-tangential, in yaml and the VO camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vio_ros.core.distortion import EQUIDISTANT, RADTAN, distortion_model, project_raw
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig, read_camera_yaml, write_camera_yaml
from vio_ros.core.vo.camera import CameraModel

K = np.array([[390.0, 0.0, 428.0], [0.0, 390.0, 242.0], [0.0, 0.0, 1.0]])
GOPRO_K1_K4 = np.array([0.0426, 0.0362, -0.0338, 0.0125])  # the shared Karma profile's


def _points(seed: int = 0, n: int = 200, max_angle_deg: float = 60.0) -> np.ndarray:
    """Camera-frame points up to ``max_angle_deg`` off the optical axis."""
    rng = np.random.default_rng(seed)
    theta = np.radians(rng.uniform(0, max_angle_deg, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                         np.cos(theta)])
    return d * rng.uniform(1.0, 30.0, (n, 1))


def test_equidistant_projection_is_the_kalibr_formula() -> None:
    p = _points()
    raw = project_raw(p, K, GOPRO_K1_K4, EQUIDISTANT)
    theta = np.arctan2(np.linalg.norm(p[:, :2], axis=1), p[:, 2])
    k1, k2, k3, k4 = GOPRO_K1_K4
    theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    r = np.linalg.norm(p[:, :2], axis=1)
    expect = K[:2, 2] + K[0, 0] * theta_d[:, None] * p[:, :2] / r[:, None]
    np.testing.assert_allclose(raw, expect, atol=1e-6)


def test_equidistant_round_trip_through_the_vo_camera() -> None:
    cam = CameraModel(K, 854, 480, GOPRO_K1_K4, "equidistant")
    p = _points(1, max_angle_deg=55.0)
    raw = cam.project_raw(p)
    ideal = cam.undistort(raw)
    np.testing.assert_allclose(ideal, cam.project(p), atol=1e-4)  # pinhole pixels of the rays
    # against OpenCV's fisheye module directly
    ref = cv2.fisheye.undistortPoints(raw.reshape(-1, 1, 2), K, GOPRO_K1_K4.reshape(4, 1), P=K)
    np.testing.assert_allclose(ideal, ref.reshape(-1, 2), atol=1e-9)


def test_radtan_is_not_equidistant() -> None:
    """The same coefficients read as radial-tangential move pixels differently (the old bug)."""
    p = _points(2, max_angle_deg=40.0)
    fish = project_raw(p, K, GOPRO_K1_K4, EQUIDISTANT)
    radtan = project_raw(p, K, GOPRO_K1_K4, RADTAN)
    assert np.max(np.linalg.norm(fish - radtan, axis=1)) > 20.0


def test_model_names_and_coefficient_counts() -> None:
    assert distortion_model("equidistant", "x") == EQUIDISTANT
    assert distortion_model("plumb_bob", "x") == RADTAN
    assert distortion_model("radial-tangential", "x") == RADTAN
    with pytest.raises(DataError, match="camera_info: distortion model 'omni'"):
        distortion_model("omni", "camera_info")
    with pytest.raises(DataError, match=r"4 coefficients k1\.\.k4, got 5"):
        CameraModel(K, 854, 480, np.zeros(5), "equidistant")
    CameraModel(K, 854, 480, np.zeros(8), "rational_polynomial")  # k4..k6 are kept


def test_camera_yaml_reads_writes_equidistant_and_rejects_unknown(tmp_path: Path) -> None:
    cfg = CameraConfig(intrinsics=np.array([390.0, 390.0, 428.0, 242.0]),
                       distortion=GOPRO_K1_K4.copy(), resolution=(854, 480),
                       distortion_model="equidistant")
    write_camera_yaml(tmp_path / "cam.yaml", cfg)
    back = read_camera_yaml(tmp_path / "cam.yaml")
    assert back.distortion_model == EQUIDISTANT
    np.testing.assert_allclose(back.distortion, GOPRO_K1_K4)
    text = (tmp_path / "cam.yaml").read_text()
    (tmp_path / "omni.yaml").write_text(text.replace("equidistant", "omni-radtan"))
    with pytest.raises(DataError, match=r"omni.yaml: distortion_model.*'omni-radtan'"):
        read_camera_yaml(tmp_path / "omni.yaml")
    (tmp_path / "five.yaml").write_text(text.replace("0.0125]", "0.0125, 0.1]"))
    with pytest.raises(DataError, match=r"five.yaml: distortion_coefficients.*got 5"):
        read_camera_yaml(tmp_path / "five.yaml")


def test_distortion_maps_send_each_raw_pixel_to_its_ray() -> None:
    from vio_ros.core.sim.renderer import distortion_maps

    mx, my = distortion_maps(K, GOPRO_K1_K4, 854, 480, "equidistant")
    v, u = np.mgrid[0:480:37, 0:854:41]
    ideal = np.column_stack([mx[v, u].ravel(), my[v, u].ravel()]).astype(np.float64)
    rays = np.column_stack([(ideal - K[:2, 2]) / K[0, 0], np.ones(len(ideal))])
    raw = project_raw(rays, K, GOPRO_K1_K4, EQUIDISTANT)
    np.testing.assert_allclose(raw, np.column_stack([u.ravel(), v.ravel()]), atol=0.05)


def test_vio_on_a_rendered_fisheye_drive_needs_the_equidistant_model(tmp_path: Path) -> None:
    """A GoPro-like lens (854x480, f 390 px, the Karma profile's k1..k4), rendered and run."""
    from vio_ros.tools import vio_run, vio_simulate

    cam = CameraConfig(T_BS=np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]]),
                       intrinsics=np.array([390.34, 390.03, 428.44, 242.63]),
                       distortion=GOPRO_K1_K4.copy(), resolution=(854, 480), rate_hz=20.0,
                       distortion_model="equidistant")
    write_camera_yaml(tmp_path / "fish.yaml", cam)
    sim = tmp_path / "sim"
    assert vio_simulate.main(["--duration", "14", "--camera-config", str(tmp_path / "fish.yaml"),
                              "--texture", "procedural", "--noise", "1", "--seed", "3",
                              "--out", str(sim)]) == 0
    assert read_camera_yaml(sim / "mav0" / "cam0" / "sensor.yaml").distortion_model == EQUIDISTANT
    assert vio_run.main(["--dataset", str(sim), "--out", str(tmp_path / "ok"), "--quiet",
                         "--no-plots"]) == 0
    import json

    m = json.loads((tmp_path / "ok" / "metrics.json").read_text())
    assert m["vo"]["tracked_fraction_after_init"] >= 0.95
    assert m["final_scale_error"] < 0.03
    # the same coefficients read as radial-tangential (the old reader): no metric estimate
    write_camera_yaml(tmp_path / "wrong.yaml", CameraConfig(
        T_BS=cam.T_BS, intrinsics=cam.intrinsics, distortion=cam.distortion,
        resolution=cam.resolution, rate_hz=20.0, distortion_model="radtan"))
    vio_run.main(["--dataset", str(sim), "--camera-config", str(tmp_path / "wrong.yaml"),
                  "--out", str(tmp_path / "wrong"), "--quiet", "--no-plots"])
    w = json.loads((tmp_path / "wrong" / "metrics.json").read_text())
    assert w.get("final_scale_error") is None or w["final_scale_error"] > 0.03
