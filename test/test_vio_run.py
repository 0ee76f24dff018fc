"""vio_run: the whole offline pipeline (VO + ESKF) on rendered and real EuRoC folders."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from vio_ros.core.io.formats import read_tum
from vio_ros.tools import vio_run


def test_vio_run_on_a_rendered_drive(rendered_drive: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert vio_run.main(["--dataset", str(rendered_drive), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    v = m["vo"]
    assert v["tracked_fraction_after_init"] >= 0.98 and v["reinitializations"] == 0
    assert v["mean_inliers"] > 60 and v["ms_per_frame_median"] > 0
    # the local BA's time is part of the VO's (a share, not the whole)
    assert v["ba_ms_per_run"] > 0 and 0.0 < v["ba_time_fraction"] < 1.0
    assert m["updates"] > 100 and m["rejected_updates"] <= 0.02 * m["updates"]
    assert m["final_scale_error"] < 0.05
    assert m["ate_se3_m"] < 0.02 * m["path_length_m"]
    assert m["vo_ate_sim3_m"] < 0.005 * m["path_length_m"]
    assert m["standstill_updates"] > 5 and m["standstill_drift_m"] < 0.05
    assert m["vo_mean_unit"] > 0 and m["final_scale_error_vs_mean_unit"] < 0.05
    assert m["local_scale_error_median"] is not None and m["local_scale_error_median"] < 0.05
    # the VO's drift: a 10 s drive is too short for the tilt's 10 s lags, not for the unit's
    assert m["vo_tilt_random_walk"] is None and m["vo_tilt_max_deg"] < 3.0
    assert m["vo_unit_random_walk"] is not None and m["vo_unit_random_walk"] < 0.05
    # its increments against the truth (a few % of the step, well under a milliradian)
    assert m["vo_increment_count"] >= v["tracked_frames"] - 5
    assert 0.0 < m["vo_increment_sigma_total_m"] < 0.05 * m["vo_increment_step_median_m"]
    assert 0.0 < m["vo_increment_sigma_theta_rad"] < 2e-3
    # the synthesised gyro agrees with the truth the images follow, to its noise
    assert 0.0 < m["gyro_vs_truth_mrad_median"] < 0.5 and m["gyro_vs_truth_windows"] > 10
    vo = read_tum(out / "vo.tum")
    assert len(vo) == v["tracked_frames"]
    fused = read_tum(out / "trajectory.tum")
    assert len(fused) > len(vo) // 2
    for name in ("scale.csv", "scale.png", "topview.png"):
        assert (out / name).stat().st_size > 0


def test_the_running_filter_gives_the_vo_bias_free_gyro_rotations(rendered_drive: Path) -> None:
    """
    Give the VO's keyframes the gyro's rotation, bias removed, once the filter runs.

    With ``vo.ba_gyro_prior`` the keyframes made while the filter runs carry the gyro's
    rotation from the keyframe before, its bias removed: the camera's true rotation within
    0.017 deg (measured; the raw gyro's, with the rendered IMU's biases, is 0.06-0.085 deg off
    over the 0.2-0.25 s between keyframes).
    """
    from vio_ros.core.geometry import quats_to_rots, so3_log
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.options import PipelineOptions
    from vio_ros.core.pipeline import Phase

    ds = read_euroc_dataset(rendered_drive)
    opts = PipelineOptions()
    opts.vo.ba_gyro_prior = True
    vio, _ = vio_run.run(ds, opts, progress=False)
    assert vio.pipeline.phase is Phase.RUNNING
    kfs = vio.vo._map.kfs
    assert len(kfs) >= 5 and all(k.R_gyro is not None for k in kfs[1:])
    assert ds.gt is not None
    R_WC = quats_to_rots(ds.gt.interpolate(np.array([k.t_ns for k in kfs])).q) \
        @ ds.camera.T_BS[:3, :3]
    for n in range(1, len(kfs)):
        truth = R_WC[n - 1].T @ R_WC[n]
        err = np.degrees(np.linalg.norm(so3_log(kfs[n].R_gyro @ truth.T)))
        assert err < 0.03
        assert 0.0 < kfs[n].gyro_sigma_rad < 0.01
    # off: no keyframe carries one
    off = PipelineOptions()
    off.vo.ba_gyro_prior = False
    vio_off, _ = vio_run.run(ds, off, progress=False)
    assert all(k.R_gyro is None for k in vio_off.vo._map.kfs)


def test_vio_run_window_and_bad_inputs(rendered_drive: Path, tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "vio_ros.tools.vio_run", *args,
                               "--out", str(tmp_path / "o"), "--quiet", "--no-plots"],
                              capture_output=True, text=True, timeout=120)

    r = run("--dataset", str(tmp_path / "missing"))
    assert r.returncode == 2 and "missing" in r.stderr and "Traceback" not in r.stderr
    r = run("--dataset", str(rendered_drive), "--start", "50")
    assert r.returncode == 2 and "fewer than 2 frames" in r.stderr
    broken = tmp_path / "broken"
    shutil.copytree(rendered_drive, broken)
    csv = broken / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[5] = "12x,foo.png"
    csv.write_text("\n".join(lines) + "\n")
    r = run("--dataset", str(broken))
    assert r.returncode == 2 and "data.csv:6" in r.stderr and "Traceback" not in r.stderr
    lines[5] = lines[6]
    csv.write_text("\n".join(lines) + "\n")
    r = run("--dataset", str(broken))
    assert r.returncode == 2 and "does not increase" in r.stderr
    import cv2

    shutil.copytree(rendered_drive, tmp_path / "b2")
    pngs = sorted((tmp_path / "b2" / "mav0" / "cam0" / "data").glob("*.png"))
    cv2.imwrite(str(pngs[3]), np.zeros((10, 10), np.uint8))  # not the camera's size: an error
    r = run("--dataset", str(tmp_path / "b2"))
    assert r.returncode == 2 and pngs[3].name in r.stderr and "Traceback" not in r.stderr
    shutil.copy(rendered_drive / "mav0" / "cam0" / "data" / pngs[3].name, pngs[3])
    # a window of the drive runs, reports its frames, and the filter starts inside it; a frame
    # that cannot be read (here 6 s into the window) is passed over, named and counted
    pngs[140].write_bytes(b"not a png")
    pngs[141].unlink()
    r = run("--dataset", str(tmp_path / "b2"), "--start", "1", "--duration", "8")
    assert r.returncode == 0, r.stderr
    assert "2 of " in r.stderr and "frames could not be read" in r.stderr
    assert pngs[140].name in r.stderr and pngs[141].name in r.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["unreadable_frames"] == 2
    assert m["unreadable_frame_files"] == [str(pngs[140]), str(pngs[141])]
    assert 153 <= m["vo"]["frames"] <= 160
    assert np.isfinite(m["realtime_factor"])
    assert m["init_delay_s"] is not None and m["final_scale_error"] < 0.03  # 0.7 % measured
    # 4 s: the motion starts 1 s in; too short for the alignment: exit 1, nothing invented
    r = run("--dataset", str(rendered_drive), "--start", "1", "--duration", "4")
    assert r.returncode == 1, r.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["init_delay_s"] is None and m["final_scale_error"] is None


def _occluded_copy(rendered_drive: Path, tmp_path: Path, frames: int) -> tuple[Path, int]:
    """Copy the rendered drive with ``frames`` black frames from 72 % of it: (folder, cut)."""
    import cv2

    gap = tmp_path / "gap"
    shutil.copytree(rendered_drive, gap)
    files = sorted((gap / "mav0" / "cam0" / "data").glob("*.png"))
    cut = int(len(files) * 0.72)
    for f in files[cut:cut + frames]:
        cv2.imwrite(str(f), np.zeros((600, 800), np.uint8))
    return gap, cut


def test_vio_run_through_an_occlusion_keeps_its_map_and_lambda(rendered_drive: Path,
                                                               tmp_path: Path) -> None:
    """
    Three black frames lose the VO's map; it is found again, so the filter keeps its lambda.

    (After 8 black frames there, in a turn, too few of the map's points are still in view: the
    VO starts a new map, tested below.)
    """
    gap, _ = _occluded_copy(rendered_drive, tmp_path, 3)
    out = tmp_path / "run"
    assert vio_run.main(["--dataset", str(gap), "--out", str(out), "--quiet", "--no-plots"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo"]["relocalizations"] == 1 and m["vo"]["reinitializations"] == 0
    assert m["vo"]["maps"] == 1 and m["reanchors"] == 0
    assert m["rejected_updates"] <= 0.05 * m["updates"]
    assert m["ate_se3_m"] < 0.03 * m["path_length_m"]
    # one unit over the whole drive, the gap included
    assert m["final_scale_error"] < 0.05


def test_vio_run_through_an_occlusion_rescales_the_new_map(rendered_drive: Path,
                                                           tmp_path: Path) -> None:
    """Without relocalisation the VO starts a new map; its unit is measured by the filter."""
    from vio_ros.core.evaluation.fusion import true_scale
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.trajectory import Trajectory

    gap, cut = _occluded_copy(rendered_drive, tmp_path, 8)
    cfg = tmp_path / "no_reloc.yaml"
    cfg.write_text("vo:\n  relocalize_max_s: 0.0\n")
    out = tmp_path / "run"
    assert vio_run.main(["--dataset", str(gap), "--out", str(out), "--quiet", "--no-plots",
                         "--config", str(cfg)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo"]["reinitializations"] == 1 and m["reanchors"] >= 1
    assert m["rejected_updates"] <= 0.05 * m["updates"]
    assert m["ate_se3_m"] < 0.03 * m["path_length_m"]
    # lambda follows the new map: compare with the second map's own Sim(3) scale
    ds = read_euroc_dataset(gap)
    vo = read_tum(out / "vo.tum")
    after = vo.t_ns > ds.frame_ns[cut + 8]
    assert ds.gt is not None
    lam2 = true_scale(Trajectory(vo.t_ns[after], vo.p[after], vo.q[after]), ds.gt, ds.camera)
    assert abs(m["final_scale"] / lam2 - 1.0) < 0.1
    # the per-map evaluation sees both maps, each against its own unit
    vio, _ = vio_run.run(ds, vio_run.load_options(str(cfg)), progress=False)
    assert vio.pipeline.init_ns is not None
    both = vio_run.scale_error_all_maps(vio, ds, vio.pipeline.init_ns, after_s=0.0)
    too_late = vio_run.scale_error_all_maps(vio, ds, vio.pipeline.init_ns, after_s=1e3)
    assert both["max_scale_error_after_s_all_maps"] is not None
    # each map against its own unit: 2.1 % at worst measured
    assert both["max_scale_error_after_s_all_maps"] < 0.05 and too_late == {
        "max_scale_error_after_s_all_maps": None, "median_scale_error_after_s_all_maps": None}
    assert m["max_scale_error_after_s_all_maps"] is None  # the drive is shorter than 20 s


def test_vio_run_reads_a_rosbag2_from_malaga_to_bag(tmp_path: Path) -> None:
    """Rendered drive -> Málaga extract -> malaga_to_bag -> vio_run (camera from the config)."""
    from vio_ros.core.io.formats import read_imu_yaml
    from vio_ros.core.sim.imu_synth import SynthOptions, builtin_drive, synthesize_imu
    from vio_ros.core.sim.malaga_writer import write_malaga_extract
    from vio_ros.tools import malaga_to_bag
    from vio_ros.tools.datasets import REPO, XSENS_YAML
    from vio_ros.tools.vio_simulate import default_camera, frame_renderer

    body = builtin_drive(16.0, 100.0, 0)
    imu, truth = synthesize_imu(body, read_imu_yaml(XSENS_YAML), SynthOptions(rate_hz=100.0))
    render = frame_renderer(truth, default_camera(20.0), "street", [])
    root = write_malaga_extract(tmp_path, "malaga-test-extract", truth, imu, stereo=False,
                                image_fn=render)
    bag = tmp_path / "bag"
    assert malaga_to_bag.main([str(root), "-o", str(bag)]) == 0
    out = tmp_path / "run"
    assert vio_run.main(["--dataset", str(bag), "--config", str(REPO / "config" / "malaga.yaml"),
                         "--out", str(out), "--quiet", "--no-plots"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo"]["frames"] > 200 and m["vo"]["tracked_fraction_after_init"] > 0.95
    assert m["updates"] > 80 and m["final_scale"] is not None
    assert m["true_scale"] is not None  # the bag's /ground_truth/odometry was used
    assert m["ate_se3_m"] < 0.05 * m["path_length_m"]
    # config/malaga.yaml's VO holds its unit with the road: the plane is found at most keyframes
    assert m["vo"]["ground_fits"] > 0.5 * m["vo"]["keyframes"]
    # the JPEG passthrough bag gives the same run through CompressedImage: the same pixels, so
    # the same VO poses (its first 7 s, past the VO's start)
    cbag = tmp_path / "cbag"
    assert malaga_to_bag.main([str(root), "-o", str(cbag), "--compressed"]) == 0
    out2 = tmp_path / "run_compressed"
    assert vio_run.main(["--dataset", str(cbag), "--image-topic", "/camera/image_raw/compressed",
                         "--config", str(REPO / "config" / "malaga.yaml"), "--out", str(out2),
                         "--duration", "7", "--quiet", "--no-plots"]) == 0
    vo, vo2 = read_tum(out / "vo.tum"), read_tum(out2 / "vo.tum")
    assert len(vo2) > 40
    np.testing.assert_array_equal(vo2.t_ns, vo.t_ns[:len(vo2)])
    np.testing.assert_allclose(vo2.p, vo.p[:len(vo2)], atol=1e-9)
    r = subprocess.run([sys.executable, "-m", "vio_ros.tools.vio_run", "--dataset", str(bag),
                        "--image-topic", "/nope", "--config", str(REPO / "config" / "malaga.yaml"),
                        "--out", str(tmp_path / "o2"), "--quiet"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "/nope" in r.stderr and "Traceback" not in r.stderr
