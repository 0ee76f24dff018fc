"""Camera-IMU calibration from the data (vio_ros.core.calibration, vio_calibrate)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import real_folder
from scipy.spatial.transform import Rotation

from vio_ros.core.calibration import align_axis, axis_ratio, kabsch, vo_clock
from vio_ros.core.geometry import so3_exp
from vio_ros.core.io.formats import CameraConfig, read_camera_yaml, read_tum, write_camera_yaml
from vio_ros.core.options import ImuNoise
from vio_ros.core.sim.imu_synth import (
    SynthOptions,
    VoSimOptions,
    forward_camera_T_BS,
    rotation_dance,
    shuttle_drive,
    simulate_vo,
    synthesize_imu,
)
from vio_ros.tools import vio_calibrate, vio_run, vio_simulate


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))


def test_kabsch_and_the_one_axis_fallback() -> None:
    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    a = rng.normal(size=(50, 3))
    assert _angle_deg(kabsch(a, a @ R.T).T @ R) < 1e-9
    assert axis_ratio(a) > 0.5
    # rotations about one axis only: the rotation about it is not observable
    one = np.outer(rng.normal(size=50), [0.0, 1.0, 0.0]) + rng.normal(0, 1e-4, (50, 3))
    assert axis_ratio(one) < 0.01
    # a prior 0.4 rad off about the (IMU's) y axis, and its y axis 0.05 rad off
    prior = R @ Rotation.from_rotvec([0.0, 0.4, 0.0]).as_matrix() \
        @ Rotation.from_rotvec([0.05, 0.0, 0.0]).as_matrix()
    got = align_axis(one @ R.T, one, prior)
    assert np.linalg.norm(got @ [0.0, 1.0, 0.0] - R @ [0.0, 1.0, 0.0]) < 1e-3  # axis aligned
    assert _angle_deg(got.T @ prior) < 2.9  # the smallest turn: about y the prior is kept


@pytest.fixture(scope="module")
def dance(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Render a calibration dance: 640x480 at 20 Hz, the camera 40 ms behind the IMU."""
    out = tmp_path_factory.mktemp("dance")
    assert vio_simulate.main(["--motion", "dance", "--duration", "16", "--camera", "vga",
                              "--noise", "1.0", "--time-offset", "0.040", "--seed", "2",
                              "--out", str(out)]) == 0
    return out


def test_vio_calibrate_recovers_offset_rotation_and_focal(dance: Path, tmp_path: Path) -> None:
    true = read_camera_yaml(dance / "mav0" / "cam0" / "sensor.yaml")
    wrong = read_camera_yaml(dance / "mav0" / "cam0" / "sensor.yaml")
    dR = Rotation.from_rotvec(np.radians(3.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    wrong.T_BS[:3, :3] = true.T_BS[:3, :3] @ dR
    wrong.intrinsics[:2] *= 1.2
    write_camera_yaml(tmp_path / "wrong.yaml", wrong)
    assert vio_calibrate.main(["--dataset", str(dance), "--camera-config",
                               str(tmp_path / "wrong.yaml"), "--out",
                               str(tmp_path / "cam.yaml")]) == 0
    cal = read_camera_yaml(tmp_path / "cam.yaml")
    assert abs(cal.time_offset_s - 0.040) < 0.002
    assert _angle_deg(cal.T_BS[:3, :3].T @ true.T_BS[:3, :3]) < 0.3
    assert abs(cal.intrinsics[0] / true.intrinsics[0] - 1.0) < 0.02
    report = json.loads((tmp_path / "cam_calibration.json").read_text())
    assert report["reliable"] and report["rotation_observable"]
    # vio_run puts the frames on the IMU clock with the offset
    assert vio_run.main(["--dataset", str(dance), "--camera-config", str(tmp_path / "cam.yaml"),
                         "--out", str(tmp_path / "run"), "--quiet", "--no-plots"]) in (0, 1)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["camera"]["time_offset_s"] == pytest.approx(cal.time_offset_s)
    cam_ns = {int(line.split(",")[0]) for line in
              (dance / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:]}
    off = round(cal.time_offset_s * 1e9)
    vo = read_tum(tmp_path / "run" / "vo.tum")
    assert len(vo) > 0 and all(int(t) - off in cam_ns for t in vo.t_ns)


def test_gopro_karma_offset_and_focal_agree_with_independent_fits(
        data_dir: Path, tmp_path: Path) -> None:
    """The data README's gyro-image fits: images at t_imu + 0.015 s, a focal of about 546 px."""
    folder = real_folder(data_dir, "gopro_karma", "mav0/imu0/data.csv")
    assert vio_calibrate.main(["--dataset", str(folder), "--out",
                               str(tmp_path / "cam.yaml")]) == 0
    cal = read_camera_yaml(tmp_path / "cam.yaml")
    assert -0.030 < cal.time_offset_s < 0.0
    assert abs(cal.intrinsics[0] / 546.0 - 1.0) < 0.1
    report = json.loads((tmp_path / "cam_calibration.json").read_text())
    assert not report["rotation_observable"]  # the gimbal holds tilt and roll: pan only


def test_gopro_max_stabilised_video_is_flagged_not_written(
        data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = real_folder(data_dir, "gopro_max", "mav0/imu0/data.csv")
    assert vio_calibrate.main(["--dataset", str(folder), "--out",
                               str(tmp_path / "cam.yaml")]) == 0
    assert "stabilised" in capsys.readouterr().err
    report = json.loads((tmp_path / "cam_calibration.json").read_text())
    assert not report["reliable"] and report["written"] == "input"
    cal = read_camera_yaml(tmp_path / "cam.yaml")
    given = read_camera_yaml(folder / "mav0" / "cam0" / "sensor.yaml")
    np.testing.assert_allclose(cal.T_BS, given.T_BS)
    assert cal.time_offset_s == 0.0


def test_gopro_max_calibrates_with_the_stabilisation_undone_and_its_vio_follows_the_gps(
        data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """
    IORI turns the images' rotations back into the body's: the fit is reliable, the VIO works.

    Measured: offset +15.7 ms (the data README: t_image = t_imu - 0.015 s), residual 23 % of
    the rotation, fx 440 px; the fused path 0.87-0.91 of the GPS path over 9.1 s in 12 runs
    (the code of 2026-12-25 before and after its faster BA, each unperturbed and with the BA's
    points moved by 1e-12 in 5 seeds: the VO is chaotic at that level), where lambda's own
    std is 17-23 %: +-15 % is what it holds in every one of them (+-10 % held in 3).
    """
    folder = real_folder(data_dir, "gopro_max", "reference/gps5.csv")
    iori = str(folder / "reference" / "iori.csv")
    cam = tmp_path / "cam.yaml"
    assert vio_calibrate.main(["--dataset", str(folder), "--image-orientation", iori,
                               "--out", str(cam)]) == 0
    report = json.loads((tmp_path / "cam_calibration.json").read_text())
    assert report["reliable"] and report["written"] == "estimate"
    assert 0.008 < report["time_offset_s"] < 0.025
    assert read_camera_yaml(cam).time_offset_s == pytest.approx(report["time_offset_s"])
    out = tmp_path / "run"
    assert vio_run.main(["--dataset", str(folder), "--camera-config", str(cam),
                         "--image-orientation", iori, "--out", str(out), "--quiet",
                         "--no-plots"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo"]["tracked_fraction"] >= 0.9 and m["camera"]["time_offset_s"] > 0.0
    assert m["init_at_end_of_data"]  # a 10.5 s walk: the alignment stays above 10 %
    assert _path_vs_gps(out / "trajectory.tum", folder) == pytest.approx(1.0, abs=0.15)
    # another clip's orientation (stamps an hour later) is named, before any tracking
    other = _another_clips_iori(folder, tmp_path)
    capsys.readouterr()
    assert vio_calibrate.main(["--dataset", str(folder), "--image-orientation", str(other),
                               "--out", str(tmp_path / "c2.yaml")]) == 2
    err = capsys.readouterr().err
    assert "other_iori.csv: no sample within 20 ms" in err and "Traceback" not in err
    assert not (tmp_path / "c2.yaml").exists()


def test_imu_noise_density_is_measured_from_white_noise_under_slow_motion() -> None:
    from vio_ros.core.imu_noise import check_noise
    from vio_ros.core.io.formats import ImuData
    from vio_ros.core.options import ImuNoise

    rng = np.random.default_rng(1)
    rate, n = 200.0, 4000
    t = np.arange(n) / rate
    slow = np.column_stack([np.sin(0.5 * t), np.cos(0.3 * t), 0.2 * t])  # motion, not noise
    w = 0.3 * slow + rng.normal(0, 2e-3 * np.sqrt(rate), (n, 3))  # density 2e-3 rad/s/rtHz
    a = 2.0 * slow + rng.normal(0, 0.02 * np.sqrt(rate), (n, 3))
    imu = ImuData((t * 1e9).astype(np.int64), w, a)
    chk = check_noise(imu, ImuNoise(gyro_noise_density=1.6e-4, accel_noise_density=2.8e-3), 3.0)
    assert chk is not None and chk.contradicted
    assert chk.gyro_density == pytest.approx(2e-3, rel=0.08)
    assert chk.accel_density == pytest.approx(0.02, rel=0.08)
    used = chk.adopted(ImuNoise(), 3.0)
    assert used.gyro_noise_density * 3.0 == pytest.approx(chk.gyro_density)
    quiet = check_noise(imu, ImuNoise(gyro_noise_density=1e-3, accel_noise_density=1e-2), 3.0)
    assert quiet is not None and not quiet.contradicted


def test_gopro_karma_vio_with_calibration_matches_the_drone_path(
        data_dir: Path, tmp_path: Path) -> None:
    """
    vio_calibrate, then vio_run: it initialises, tracks, and its path is the drone's +-15 %.

    Measured: 1.06-1.12 of the drone's GPS/INS path in 12 runs (as the MAX test above: two
    codes, each unperturbed and in 5 rounding-level perturbations of its BA); +-10 % held in 8.
    """
    folder = real_folder(data_dir, "gopro_karma", "reference/lned.csv")
    assert vio_calibrate.main(["--dataset", str(folder), "--out",
                               str(tmp_path / "cam.yaml")]) == 0
    assert vio_run.main(["--dataset", str(folder), "--camera-config", str(tmp_path / "cam.yaml"),
                         "--imu-noise", "auto", "--out", str(tmp_path / "run"), "--quiet",
                         "--no-plots"]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["vo"]["tracked_fraction"] >= 0.8 and m["updates"] > 100
    noise = m["imu_noise_from_data"]
    assert noise["adopted"] and 0.7e-3 < noise["gyro_density"] < 3.7e-3  # the README's range
    assert m["camera"]["time_offset_s"] != 0.0
    fused = read_tum(tmp_path / "run" / "trajectory.tum")
    ref = np.loadtxt(folder / "reference" / "lned.csv", delimiter=",", comments="#")
    t_ref = ref[:, 0].astype(np.int64)
    k = (t_ref >= fused.t_ns[0]) & (t_ref <= fused.t_ns[-1])
    assert (t_ref[k][-1] - t_ref[k][0]) * 1e-9 >= 5.0
    length = float(np.sum(np.linalg.norm(np.diff(fused.interpolate(t_ref[k]).p, axis=0), axis=1)))
    ref_length = float(np.sum(np.linalg.norm(np.diff(ref[k, 2:5], axis=0), axis=1)))
    assert abs(length / ref_length - 1.0) < 0.15


def _vo_vs_gyro_deg(vio: vio_run.VisualInertialOdometry, imu: object,
                    step: int = 30) -> list[float]:
    """Rotation of the camera body per ~1 s: the VO's (as fused) against the gyro's [deg]."""
    from vio_ros.core.geometry import quat_to_rot, so3_log
    from vio_ros.core.vio import GyroIntegrator

    gyro = GyroIntegrator(horizon_s=60.0)
    for t, w in zip(imu.t_ns.tolist(), imu.w):  # type: ignore[attr-defined]
        gyro.add(t, w)
    fused = [r for r in vio.results if r.measurement() is not None]
    out = []
    for a, b in zip(fused[::step], fused[step::step]):
        R_g = gyro.rotation(a.t_ns, b.t_ns)
        if R_g is None:
            continue
        qa, qb = (vio.fused_q_VC(r) for r in (a, b))
        R_vo = quat_to_rot(qa).T @ quat_to_rot(qb)
        out.append(math.degrees(float(np.linalg.norm(so3_log(R_vo.T @ R_g)))))
    return out


def _another_clips_iori(folder: Path, tmp_path: Path) -> Path:
    """Write the clip's IORI with every stamp an hour later (covers none of its frames)."""
    lines = (folder / "reference" / "iori.csv").read_text().splitlines()
    shifted = [lines[0]] + [f"{int(r.split(',', 1)[0]) + 3_600_000_000_000},{r.split(',', 1)[1]}"
                            for r in lines[1:] if r.strip()]
    other = tmp_path / "other_iori.csv"
    other.write_text("\n".join(shifted) + "\n")
    return other


def _path_vs_gps(fused: vio_run.VisualInertialOdometry | Path, folder: Path) -> float:
    """
    Fused path length / GPS path length (horizontal, ~1 s steps) over the fused span.

    ``fused``: a run, or a trajectory.tum.
    """
    gps = np.loadtxt(folder / "reference" / "gps5.csv", delimiter=",", comments="#")
    t = gps[:, 0].astype(np.int64)
    lat, lon = np.radians(gps[:, 1]), np.radians(gps[:, 2])
    xy = 6378137.0 * np.column_stack([(lon - lon[0]) * np.cos(lat[0]), lat - lat[0]])
    if isinstance(fused, Path):
        traj = read_tum(fused)
        t_f, p_f = traj.t_ns, traj.p
    else:
        t_f = np.array([r.t_ns for r in fused.pipeline.records])
        p_f = np.array([r.p_WI for r in fused.pipeline.records])
    k = np.nonzero((t >= t_f[0]) & (t <= t_f[-1]))[0]
    k = k[::max(1, round(len(t) / ((t[-1] - t[0]) * 1e-9)))]  # ~1 s steps
    assert (t[k[-1]] - t[k[0]]) * 1e-9 >= 5.0
    p_k = np.column_stack([np.interp(t[k], t_f, p_f[:, i]) for i in range(3)])
    return float(np.sum(np.linalg.norm(np.diff(p_k, axis=0), axis=1))
                 / np.sum(np.linalg.norm(np.diff(xy[k], axis=0), axis=1)))


def test_gopro_max_image_orientation_undoes_the_stabilisation(
        data_dir: Path, tmp_path: Path) -> None:
    """
    With IORI undone per frame, the VO's rotations are the camera body's: they match the gyro.

    Measured over ten 1 s steps: median 2.0 deg (max 13.9) without, 0.34 (max 0.96) with it.
    """
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.io.formats import read_image_orientation

    folder = real_folder(data_dir, "gopro_max", "reference/iori.csv")
    ds = read_euroc_dataset(folder)
    ori = read_image_orientation(folder / "reference" / "iori.csv")
    assert len(ori) == 316
    raw, _ = vio_run.run(ds, vio_run.PipelineOptions(), True, False)
    undone, _ = vio_run.run(ds, vio_run.PipelineOptions(), True, False, ori)
    e_raw, e_undone = _vo_vs_gyro_deg(raw, ds.imu), _vo_vs_gyro_deg(undone, ds.imu)
    assert len(e_raw) >= 8 and len(e_undone) >= 8
    assert float(np.median(e_raw)) > 1.5 and max(e_raw) > 5.0
    assert float(np.median(e_undone)) < 0.3 * float(np.median(e_raw)) and max(e_undone) < 1.5
    # the 10.5 s walk never gives a 10 % alignment: the filter starts when the clip ends, from
    # the whole window (lambda0 +-19-23 %); its path is then the GPS path's +-15 %, with the
    # stabilisation undone or not (measured 0.88 and 0.99 over 9.2 s)
    for vio in (raw, undone):
        assert vio.pipeline.started_at_end
        assert _path_vs_gps(vio, folder) == pytest.approx(1.0, abs=0.15)
    # vio_run reports it; a broken file is named with its line
    out = tmp_path / "o"
    vio_run.main(["--dataset", str(folder), "--image-orientation",
                  str(folder / "reference" / "iori.csv"), "--out", str(out), "--quiet",
                  "--no-plots", "--duration", "3"])
    m = json.loads((out / "metrics.json").read_text())
    assert m["image_orientation"]["samples"] == 316
    bad = tmp_path / "iori.csv"
    lines = (folder / "reference" / "iori.csv").read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0] + ",nan"
    bad.write_text("\n".join(lines) + "\n")
    from vio_ros.core.io.errors import DataError

    with pytest.raises(DataError, match=r"iori.csv:4"):
        read_image_orientation(bad)
    r = vio_run.main(["--dataset", str(folder), "--image-orientation",
                      str(_another_clips_iori(folder, tmp_path)), "--out", str(tmp_path / "o2"),
                      "--quiet", "--no-plots"])
    assert r == 2 and not (tmp_path / "o2" / "metrics.json").exists()


def test_pair_rotations_of_a_stabilised_video_are_turned_back_into_the_body_s() -> None:
    """Rays r_img = A r_body: the images' pair rotation R_img gives R_body = A1^T R_img A0."""
    from vio_ros.core.calibration import PairTracks

    rng = np.random.default_rng(3)
    A0, A1, R_body = (Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix() for _ in range(3))
    r0 = rng.normal(0, 1, (30, 3)) + np.array([0.0, 0.0, 3.0])
    r0 /= np.linalg.norm(r0, axis=1, keepdims=True)
    r1 = r0 @ R_body.T
    R_img = kabsch(r0 @ A0.T, r1 @ A1.T)
    pair = PairTracks(0, 1, np.zeros((0, 2)), np.zeros((0, 2)), A0, A1)
    np.testing.assert_allclose(pair.body_rotation(R_img), R_body, atol=1e-9)
    np.testing.assert_allclose(pair.image_rotation(R_body), R_img, atol=1e-9)
    plain = PairTracks(0, 1, np.zeros((0, 2)), np.zeros((0, 2)))
    np.testing.assert_allclose(plain.body_rotation(R_img), R_img)


@pytest.mark.parametrize("offset_s", [0.0, 0.08, -0.05])
def test_vo_clock_recovers_a_vo_time_offset_from_its_rotation(offset_s: float) -> None:
    """A VO stamped ``offset_s`` early (t_imu = t_vo + offset): found from rotation alone."""
    imu, truth = synthesize_imu(rotation_dance(30.0, 200.0, 0), ImuNoise(),
                                SynthOptions(rate_hz=200.0, seed=1))
    T_BS = forward_camera_T_BS()
    vo = simulate_vo(truth, T_BS, VoSimOptions(scale=2.0, seed=2))
    r = vo_clock(vo.t_ns - round(offset_s * 1e9), vo.q, imu, CameraConfig(T_BS=T_BS))
    assert r is not None and r.reliable
    assert r.time_offset_s == pytest.approx(offset_s, abs=0.002)
    assert 0.0 < r.sigma_s < 0.002


def test_vo_clock_on_a_straight_drive_is_not_reliable() -> None:
    """The shuttle (straight runs, little turning): an estimate, flagged, with a large std."""
    imu, truth = synthesize_imu(shuttle_drive(60.0, 200.0), ImuNoise(),
                                SynthOptions(rate_hz=200.0, seed=1))
    T_BS = forward_camera_T_BS()
    vo = simulate_vo(truth, T_BS, VoSimOptions(scale=2.0, seed=2))
    r = vo_clock(vo.t_ns, vo.q, imu, CameraConfig(T_BS=T_BS))
    assert r is not None and not r.reliable and r.sigma_s > 0.005
    assert vo_clock(vo.t_ns[:10], vo.q[:10], imu, CameraConfig(T_BS=T_BS)) is None


def test_kabsch_weights_and_a_proper_rotation() -> None:
    rng = np.random.default_rng(11)
    a = rng.normal(size=(30, 3))
    R = so3_exp(np.array([0.4, -1.1, 0.7]))
    b = a @ R.T
    np.testing.assert_allclose(kabsch(a, b), R, atol=1e-12)
    b_out = b.copy()
    b_out[0] = [50.0, -40.0, 30.0]  # one wild pair, weighted out
    w = np.ones(30)
    w[0] = 0.0
    np.testing.assert_allclose(kabsch(a, b_out, w), R, atol=1e-12)
    assert np.abs(kabsch(a, b_out) - R).max() > 1e-3
    M = kabsch(a, a * [1.0, 1.0, -1.0])  # a mirror: still a rotation
    assert np.linalg.det(M) == pytest.approx(1.0)
    # rotation vectors about one axis, then spread over two and three
    one_axis = np.outer(rng.normal(size=20), [0.0, 0.0, 1.0])
    assert axis_ratio(one_axis) == pytest.approx(0.0, abs=1e-12)
    three = np.diag([3.0, 2.0, 1.0])
    assert axis_ratio(three) == pytest.approx(2.0 / 3.0)
