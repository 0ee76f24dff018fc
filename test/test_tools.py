"""
Console scripts end to end on data the tests generate.

Covers vio_fuse, vio_sweep, vio_synth_imu, vio_demo, and their error handling (one clear line
naming the input, exit code 2).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vio_ros.core.eskf import Eskf, ImuSample
from vio_ros.core.evaluation.fusion import FusionInputs
from vio_ros.core.geometry import quat_to_rot, rot_to_quat, small_angle_error, so3_exp
from vio_ros.core.io.formats import (
    CameraConfig,
    read_camera_yaml,
    read_euroc_imu,
    read_tum,
    write_camera_yaml,
    write_euroc_imu,
    write_imu_yaml,
    write_tum,
)
from vio_ros.core.options import FilterOptions, ImuNoise
from vio_ros.core.sim.imu_synth import (
    R_CB_KITTI,
    SynthOptions,
    VoSimOptions,
    builtin_drive,
    forward_camera_T_BS,
    rotation_dance,
    simulate_vo,
    synthesize_imu,
)
from vio_ros.core.state import NominalState
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools import vio_fuse, vio_sweep, vio_synth_imu
from vio_ros.tools.common import noise_note, resolve_time_offset


def write_inputs(inputs: FusionInputs, d: Path) -> dict[str, str]:
    assert inputs.gt is not None
    write_euroc_imu(d / "imu.csv", inputs.imu)
    write_tum(d / "vo.tum", inputs.vo)
    write_tum(d / "gt.tum", inputs.gt)
    write_imu_yaml(d / "imu.yaml", inputs.noise)
    write_camera_yaml(d / "cam.yaml", inputs.camera)
    return {k: str(d / v) for k, v in
            {"imu": "imu.csv", "vo": "vo.tum", "gt": "gt.tum", "imu_yaml": "imu.yaml",
             "cam": "cam.yaml"}.items()}


def fuse_args(f: dict[str, str], out: Path, *extra: str) -> list[str]:
    return ["--imu", f["imu"], "--vo", f["vo"], "--imu-config", f["imu_yaml"],
            "--camera-config", f["cam"], "--gt", f["gt"], "--out", str(out), *extra]


def test_vio_fuse_writes_every_output_with_sane_metrics(
        sim_drive: FusionInputs, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = write_inputs(sim_drive, tmp_path)
    out = tmp_path / "out"
    assert vio_fuse.main(fuse_args(f, out, "--initial-scale-offset", "0.8")) == 0
    for name in ("trajectory.tum", "scale.csv", "metrics.json", "scale.png", "topview.png",
                 "biases.png", "speed_yaw.png"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert abs(m["true_scale"] - 2.5) < 0.01
    assert m["final_scale_error"] < 0.03
    assert m["t_within_5pct"] is not None
    assert m["ate_se3_m"] < 2.0
    for key in ("final_scale", "t_within_2pct", "sigma_coverage", "ate_posyaw_m",
                "vo_ate_sim3_m", "updates", "rejected_updates", "nis_mean", "runtime_s"):
        assert key in m
    # the simulated VO's pose noise is white: it neither tilts nor walks in unit
    assert m["vo_tilt_random_walk"] < 5e-4 and m["vo_unit_random_walk"] < 1e-3
    assert m["tilt_lag_s"] == 10.0 and m["vo_tilt_max_deg"] < 2.0
    # its increments: white pose noise differenced (0.02 m, 0.003 rad per pose: sqrt(2) x
    # that per increment, lag 1 of -0.5, ten increments sum to two poses' noise)
    assert m["vo_increment_sigma_total_m"] == pytest.approx(0.02 * np.sqrt(2), rel=0.15)
    assert m["vo_increment_sigma_theta_rad"] == pytest.approx(0.003 * np.sqrt(2), rel=0.15)
    assert m["vo_increment_lag1"] == pytest.approx(-0.5, abs=0.1)
    assert m["vo_increment_sum_ratio"] < 0.3 and m["vo_increment_count"] > 300
    err = capsys.readouterr().err
    assert "drifts faster" not in err and "increments" not in err  # absolute poses: no note
    assert "scatter more" not in err  # the default R is wider than the simulated VO's noise
    assert m["innovation_sqrt_R"][3:] == pytest.approx([0.05] * 3)  # vo_sigma_theta
    assert max(m["innovation_rms"][3:]) < 0.01  # the simulated 0.003 rad, and the state's
    rows = (out / "scale.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,lambda,sigma_lambda") and len(rows) > 100
    assert len(read_tum(out / "trajectory.tum")) == m["updates"] + m["rejected_updates"]


def test_vio_fuse_says_when_the_vo_scatters_more_than_its_noise_option(
        sim_drive: FusionInputs, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """
    An R far below the VO's noise (0.02 m, 0.003 rad simulated): one line naming both options.

    Without a truth too (the note reads the innovation split, not the truth).
    """
    f = write_inputs(sim_drive, tmp_path)
    cfg = tmp_path / "tight.yaml"
    cfg.write_text("filter:\n  vo_sigma_p: 0.004\n  vo_sigma_theta: 0.0005\n")
    args = fuse_args(f, tmp_path / "o", "--config", str(cfg), "--no-plots")
    gt = args.index("--gt")
    assert vio_fuse.main(args[:gt] + args[gt + 2:]) == 0
    err = capsys.readouterr().err
    note = [line for line in err.splitlines() if "scatter more than the filter assumes" in line]
    assert len(note) == 1, err
    assert "filter.vo_sigma_p (x lambda)" in note[0] and "filter.vo_sigma_theta" in note[0]
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["innovation_rms"][3] > 2 * m["innovation_sqrt_R"][3] and m["nis_mean"] > 6.0


def test_the_noise_note_reads_the_innovation_split() -> None:
    """Residuals above 2x sqrt R, a NIS over 12 or a fifth of the poses gated; else None."""
    calm = {"innovation_rms": [0.01] * 3 + [0.002] * 3, "innovation_sqrt_R": [0.1] * 3
            + [0.05] * 3, "nis_mean": 0.3, "updates": 100, "rejection_reasons": {"gated": 3}}
    assert noise_note("vio_run", calm) is None
    assert noise_note("vio_run", {}) is None  # no updates: nothing to say
    gated = dict(calm, rejection_reasons={"gated": 40})
    assert "40 of 140 poses gated" in (noise_note("vio_run", gated) or "")
    wide = dict(calm, innovation_rms=[0.3] * 3 + [0.002] * 3, nis_mean=20.0)
    note = noise_note("vio_fuse", wide)
    assert note is not None and note.startswith("vio_fuse: the VO's poses scatter more")
    assert "position residuals 0.3 VO units RMS per axis against 0.1" in note
    assert "rotation" not in note.split("NIS")[0]
    assert "NIS 20.00" in (noise_note("vio_run", dict(calm, nis_mean=20.0)) or "")


def test_vio_fuse_vo_scale_multiplies_the_true_scale(
        sim_drive: FusionInputs, tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    assert vio_fuse.main(fuse_args(f, tmp_path / "o", "--vo-scale", "2", "--no-plots")) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert abs(m["true_scale"] - 5.0) < 0.02
    assert m["final_scale_error"] < 0.03


def run_cli(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=120)


def test_vio_fuse_bad_input_is_one_clear_line(sim_drive: FusionInputs, tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    lines = Path(f["vo"]).read_text().splitlines()
    lines[5] = lines[5].replace(" ", " nan ", 1)
    Path(f["vo"]).write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, out))
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert f"{f['vo']}:6:" in res.stderr
    assert not out.exists()


def test_vio_fuse_rejects_non_overlapping_imu_and_vo(
        sim_drive: FusionInputs, tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    vo = read_tum(f["vo"])
    vo.t_ns = vo.t_ns + 10**12
    write_tum(f["vo"], vo)
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, tmp_path / "out"))
    assert res.returncode == 2 and "overlap" in res.stderr and "Traceback" not in res.stderr


def test_vio_fuse_option_errors_name_the_option(sim_drive: FusionInputs, tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    cfg = tmp_path / "params.yaml"
    cfg.write_text("filter:\n  vo_sigma_p: -1\n")
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, tmp_path / "o", "--config", str(cfg)))
    assert res.returncode == 2 and "FilterOptions.vo_sigma_p" in res.stderr
    cfg.write_text("filter:\n  no_such_option: 1\n")
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, tmp_path / "o", "--config", str(cfg)))
    assert res.returncode == 2 and "unknown option 'no_such_option'" in res.stderr
    # a directory, bytes that are not UTF-8, a key given twice: one line each, no traceback
    cfg.write_bytes(b"\xff\xfe\x00")
    for bad, says in ((tmp_path, "cannot read"), (cfg, "cannot read: 'utf-8' codec")):
        res = run_cli("vio_ros.tools.vio_fuse",
                      *fuse_args(f, tmp_path / "o", "--config", str(bad)))
        assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr
    cfg.write_text("filter:\n  vo_sigma_p: 0.1\n  vo_sigma_p: 0.2\n")
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, tmp_path / "o", "--config", str(cfg)))
    assert res.returncode == 2 and "params.yaml:3: invalid YAML: key 'vo_sigma_p' given twice" \
        in res.stderr
    assert not (tmp_path / "o").exists()
    res = run_cli("vio_ros.tools.vio_fuse", "--imu", f["imu"], "--vo", f["vo"],
                  "--imu-config", f["imu_yaml"], "--out", str(tmp_path / "o"),
                  "--initial-scale-offset", "0.8")
    assert res.returncode == 2 and "needs --gt" in res.stderr


@pytest.mark.parametrize(("tool", "extra", "says"), [
    ("vio_fuse", ["--vo-scale", "inf"], "argument --vo-scale: 'inf' is not a finite number"),
    ("vio_fuse", ["--vo-scale", "1e7"], "--vo-scale: 10000000.0 is not a VO unit in [1e-06, 1e+"),
    ("vio_fuse", ["--vo-scale", "1e300"], "argument --vo-scale: '1e300' is not a finite"),
    ("vio_fuse", ["--initial-scale", "1e300"], "--initial-scale: 1e+300 is not a VO unit"),
    ("vio_fuse", ["--initial-scale", "1e-7"], "--initial-scale: 1e-07 is not a VO unit"),
    ("vio_fuse", ["--initial-scale-offset", "nan"],
     "argument --initial-scale-offset: 'nan' is not a finite number"),
    ("vio_fuse", ["--initial-scale-offset", "2000"],
     "--initial-scale-offset: 2000.0: must be > 0 and at most 1000"),
    ("vio_sweep", ["--true-scales", "1,nan"], "--true-scales: '1,nan': need"),
    ("vio_sweep", ["--offsets", "inf"], "--offsets: 'inf': need positive"),
])
def test_a_scale_no_vo_has_is_one_line(sim_drive: FusionInputs, tmp_path: Path, tool: str,
                                       extra: list[str], says: str) -> None:
    f = write_inputs(sim_drive, tmp_path)
    res = run_cli(f"vio_ros.tools.{tool}", *fuse_args(f, tmp_path / "o", *extra))
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, \
        res.stderr
    assert not (tmp_path / "o").exists()


def test_vio_sweep_small_grid(sim_drive: FusionInputs, tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    out = tmp_path / "sweep"
    args = fuse_args(f, out, "--true-scales", "0.5,3", "--offsets", "0.8,1.2", "--jobs", "2")
    assert vio_sweep.main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["cases"] == 4
    assert s["max_final_scale_error"] < 0.03
    for key in ("rms_final_scale_error_rel", "rms_final_scale_error_abs",
                "median_t_within_5pct", "max_t_within_5pct", "min_sigma_coverage",
                "min_sigma_coverage_after_t5", "mean_scale_rms_error_abs"):
        assert s[key] is not None
    # two true scales x two offsets: with s = ln(lambda) and R ~ lambda, two experiments
    assert s["independent_experiments"] == 2
    assert 0.0 < s["min_nis_mean"] <= s["max_nis_mean"] < 100.0
    assert 0.0 < s["min_scale_nees_mean"] <= s["max_scale_nees_mean"]
    # coverage from the filter start counts the first seconds too: never above the later one
    assert s["min_sigma_coverage"] <= s["min_sigma_coverage_after_t5"]
    rows = (out / "summary.csv").read_text().splitlines()
    assert len(rows) == 5
    assert (out / "convergence.png").stat().st_size > 0


def kitti_file_from_drive(d: Path, duration: float = 30.0) -> None:
    """Write a KITTI-format camera-0 trajectory (and times) of the built-in drive."""
    body = builtin_drive(duration, 10.0, seed=5)
    R_BC = R_CB_KITTI.T
    lines = []
    for p, q in zip(body.p, body.q):
        R_KC = R_BC.T @ quat_to_rot(q) @ R_BC  # KITTI world = first camera frame
        t_KC = R_BC.T @ p
        lines.append(" ".join(f"{v:.9e}" for v in np.hstack([R_KC, t_KC[:, None]]).ravel()))
    (d / "poses.txt").write_text("\n".join(lines) + "\n")
    times = (body.t_ns - body.t_ns[0]) * 1e-9
    (d / "times.txt").write_text("\n".join(f"{t:.6e}" for t in times) + "\n")


def test_synth_imu_noise_free_integrates_back_to_the_trajectory(tmp_path: Path) -> None:
    kitti_file_from_drive(tmp_path)
    imu_yaml = tmp_path / "n.yaml"
    imu_yaml.write_text("accelerometer_noise_density: 1e-3\ngyroscope_noise_density: 1e-4\n"
                        "accelerometer_random_walk: 1e-4\ngyroscope_random_walk: 1e-5\n")
    out = tmp_path / "synth"
    assert vio_synth_imu.main([str(tmp_path / "poses.txt"), "--times",
                               str(tmp_path / "times.txt"), "--imu-config", str(imu_yaml),
                               "--noise-free", "--lever", "0.5,0,1.2", "--out",
                               str(out)]) == 0
    imu = read_euroc_imu(out / "imu0.csv")
    truth = read_tum(out / "groundtruth.tum")
    cam = read_camera_yaml(out / "camera.yaml")
    np.testing.assert_allclose(cam.T_BS[:3, 3], [0.5, 0.0, 1.2])
    # gravity along KITTI camera +y -> the synthesised accelerometer reads +g on body z at rest
    assert abs(imu.a[0, 2] - 9.81) < 0.05
    f = Eskf(FilterOptions(), read_imu_yaml_free())
    x = NominalState(p_WI=truth.p[0].copy(), q_WI=truth.q[0].copy())
    x.v_WI = (truth.p[1] - truth.p[0]) / ((truth.t_ns[1] - truth.t_ns[0]) * 1e-9)
    samples = list(imu.samples())
    f.initialize(samples[0], x, f.default_sigmas(0.1))
    for s in samples[1:]:
        f.propagate(ImuSample(s.t_ns, s.w, s.a))
    assert np.linalg.norm(f.x.p_WI - truth.p[-1]) < 0.5  # 30 s dead reckoning, ~200 m
    assert np.linalg.norm(small_angle_error(f.x.q_WI, truth.q[-1])) < 1e-3
    # and the body truth is the camera trajectory moved by the lever arm
    cam_pos = truth.p + np.einsum("nij,j->ni", np.array([quat_to_rot(q) for q in truth.q]),
                                  cam.T_BS[:3, 3])
    # ... which is the KITTI camera trajectory written above (the drive's positions; stamps
    # from times.txt), while the body itself is the lever arm's 1.3 m away from it
    from vio_ros.core.trajectory import Trajectory

    drive = builtin_drive(30.0, 10.0, seed=5)
    drive = Trajectory(drive.t_ns - drive.t_ns[0], drive.p, drive.q)
    t = drive.t_ns[drive.t_ns <= truth.t_ns[-1]]
    got = Trajectory(truth.t_ns, cam_pos, truth.q).interpolate(t).p
    np.testing.assert_allclose(got, drive.interpolate(t).p, atol=1e-6)
    body_off = np.linalg.norm(truth.interpolate(t).p - drive.interpolate(t).p, axis=1)
    np.testing.assert_allclose(body_off, np.hypot(0.5, 1.2), atol=1e-6)


def test_synth_imu_says_what_of_the_trajectory_no_vehicle_does(
        tmp_path: Path, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """
    vio_synth_imu warns, naming the file, where the IMU will follow a flaw of its trajectory.

    KITTI 00's truth: its speed jumps and the 9 stretches where it holds its angular rate, with
    the first of each and the 60 s windows free of them; the built-in (noise-free) drive holds
    its rate on its straights and steady turns, which the warning says is by construction.
    """
    k = data_dir / "kitti00"
    yaml = str(Path(__file__).resolve().parents[1] / "config" / "xsens_mti.yaml")
    assert vio_synth_imu.main([str(k / "poses_gt.txt"), "--times", str(k / "times.txt"),
                               "--imu-config", yaml, "--out", str(tmp_path / "k")]) == 0
    err = capsys.readouterr().err
    assert err.startswith(f"vio_synth_imu: warning: {k / 'poses_gt.txt'}: its speed jumps ")
    assert "first at 35.9 s" in err and "over 9 stretches of at least 1 s" in err
    assert "windows free of them start at: 38.4" in err and len(err.splitlines()) == 1
    kitti_file_from_drive(tmp_path)
    assert vio_synth_imu.main([str(tmp_path / "poses.txt"), "--times",
                               str(tmp_path / "times.txt"), "--imu-config", yaml,
                               "--out", str(tmp_path / "d")]) == 0
    err = capsys.readouterr().err
    assert "holds its angular rate" in err and "by construction" in err
    assert "speed jumps" not in err
    flat = Trajectory(np.arange(50, dtype=np.int64) * 100_000_000,
                      np.column_stack([np.arange(50.0), np.zeros(50), np.zeros(50)]),
                      np.array([rot_to_quat(so3_exp(np.array([0.0, 0.0, 0.01 * np.sin(i)])))
                                for i in range(50)]))
    assert vio_synth_imu.truth_flaws(flat) == ""  # a rate that keeps changing


def read_imu_yaml_free():  # type: ignore[no-untyped-def]
    from vio_ros.core.options import ImuNoise

    return ImuNoise()


def test_synth_imu_bad_trajectory_names_the_file(tmp_path: Path) -> None:
    (tmp_path / "p.txt").write_text("1 0 0\n")
    (tmp_path / "t.txt").write_text("0\n")
    res = run_cli("vio_ros.tools.vio_synth_imu", str(tmp_path / "p.txt"), "--times",
                  str(tmp_path / "t.txt"), "--imu-config", "config/xsens_mti.yaml", "--out",
                  str(tmp_path / "o"))
    assert res.returncode == 2 and "p.txt:1: expected 12 values" in res.stderr


@pytest.mark.parametrize(("extra", "poses", "says"), [
    (["--lever", "nan,0,0"], 10, "--lever: 'nan,0,0' is not x,y,z (finite"),
    (["--lever", "0,0,500"], 10, "--lever: '0,0,500' is not a camera-IMU lever arm"),
    (["--initial-accel-bias", "-1"], 10, "--initial-accel-bias: -1.0 is not a standard dev"),
    (["--initial-gyro-bias", "inf"], 10, "argument --initial-gyro-bias: 'inf' is not a finite"),
    (["--seed", "-1"], 10, "argument --seed: -1 is not a seed (an integer >= 0)"),
    (["--rate", "1e9"], 10, "--rate: 1000000000.0 must be > 0 and at most 10000 Hz"),
    ([], 3, "3 poses: at least 4 are needed"),
])
def test_synth_imu_bad_arguments_are_one_line_and_write_nothing(
        tmp_path: Path, extra: list[str], poses: int, says: str) -> None:
    """Each of these was a traceback (or, inf, an IMU file of inf), found by mutating them."""
    line = "1 0 0 0 0 1 0 0 0 0 1 {z}\n"
    (tmp_path / "p.txt").write_text("".join(line.format(z=0.5 * k) for k in range(poses)))
    (tmp_path / "t.txt").write_text("".join(f"{0.1 * k:.1f}\n" for k in range(poses)))
    res = run_cli("vio_ros.tools.vio_synth_imu", str(tmp_path / "p.txt"), "--times",
                  str(tmp_path / "t.txt"), "--imu-config", "config/xsens_mti.yaml", "--out",
                  str(tmp_path / "o"), *extra)
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, \
        res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv", [["--duration", "60"]])
def test_vio_demo_runs_and_converges(tmp_path: Path, argv: list[str]) -> None:
    res = run_cli("vio_ros.tools.vio_demo", "--out", str(tmp_path / "demo"), *argv)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert m["final_scale_error"] < 0.03
    assert (tmp_path / "demo" / "scale.png").exists()


def test_summary_line_survives_missing_metrics() -> None:
    m = {"updates": 0, "rejected_updates": 0, "final_scale": None, "final_scale_error": None,
         "t_within_5pct": None, "ate_se3_m": None}
    line = vio_fuse.summary_line(m, 2.0)
    assert "final lambda = n/a" in line and "ATE n/a" in line


def test_vio_fuse_warns_when_the_vo_never_moves(sim_drive: FusionInputs, tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    vo = read_tum(f["vo"])
    vo.p[:] = vo.p[0]
    write_tum(f["vo"], vo)
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, tmp_path / "out", "--no-plots"))
    assert res.returncode == 1 and "never initialised" in res.stderr
    assert "Traceback" not in res.stderr
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["final_scale"] is None


def test_print_options_round_trips_and_matches_the_shipped_defaults(tmp_path: Path) -> None:
    from vio_ros.core.options import PipelineOptions, to_yaml
    from vio_ros.tools.common import load_options

    res = run_cli("vio_ros.tools.vio_fuse", "--print-options")
    assert res.returncode == 0
    (tmp_path / "o.yaml").write_text(res.stdout)
    assert load_options(str(tmp_path / "o.yaml")) == PipelineOptions()
    shipped = Path(__file__).resolve().parents[1] / "config" / "defaults.yaml"
    assert shipped.read_text() == to_yaml(PipelineOptions()), "regenerate config/defaults.yaml"
    (tmp_path / "c.yaml").write_text("filter:\n  scale_random_walk: 1e-3\n")
    res = run_cli("vio_ros.tools.vio_sweep", "--config", str(tmp_path / "c.yaml"),
                  "--print-options")
    assert "scale_random_walk: 0.001" in res.stdout


def test_true_scale_uses_the_span_the_filter_fused(sim_drive: FusionInputs) -> None:
    """VO poses outside the IMU's span were never fused: they do not set the true scale."""
    from dataclasses import replace

    from vio_ros.core.evaluation.fusion import fused_span, true_scale
    from vio_ros.core.trajectory import Trajectory

    assert sim_drive.gt is not None
    vo = sim_drive.vo
    t_half = int(vo.t_ns[len(vo) // 2])
    # a VO whose unit doubles half-way; the IMU covers only the first half
    p = vo.p.copy()
    late = vo.t_ns > t_half
    p[late] = p[late] * 2.0 - vo.p[late][0]
    vo2 = Trajectory(vo.t_ns, p, vo.q)
    imu = sim_drive.imu
    k = int(np.searchsorted(imu.t_ns, t_half))
    inputs = replace(sim_drive, vo=vo2, imu=type(imu)(imu.t_ns[:k], imu.w[:k], imu.a[:k]))
    span = fused_span(inputs)
    assert span == (int(imu.t_ns[0]), int(imu.t_ns[k - 1]))
    lam_fused = true_scale(vo2, sim_drive.gt, sim_drive.camera, span)
    lam_all = true_scale(vo2, sim_drive.gt, sim_drive.camera)
    assert lam_fused == pytest.approx(2.5, rel=0.005)
    assert lam_all > 2.9  # the unfused second half pulls it towards 5


def test_segment_cuts_every_stream_to_the_window(sim_drive: FusionInputs) -> None:
    from vio_ros.core.evaluation.fusion import segment
    from vio_ros.core.io.errors import DataError

    seg = segment(sim_drive, 10.0, 20.0)
    t0 = max(int(sim_drive.imu.t_ns[0]), int(sim_drive.vo.t_ns[0])) + 10 * 10**9
    assert seg.gt is not None
    for t in (seg.imu.t_ns, seg.vo.t_ns, seg.gt.t_ns):
        assert t[0] >= t0 and t[-1] <= t0 + 20 * 10**9
        assert (t[-1] - t[0]) * 1e-9 > 19.8
    assert len(seg.imu) == len(seg.imu.w) == len(seg.imu.a)
    to_end = segment(sim_drive, 30.0, None)
    assert to_end.imu.t_ns[-1] == sim_drive.imu.t_ns[-1]
    with pytest.raises(DataError, match="segment from 100"):
        segment(sim_drive, 100.0, 5.0)


def test_vio_fuse_time_offset_moves_the_vo_onto_the_imu_clock(
        sim_drive: FusionInputs, tmp_path: Path) -> None:
    """``--time-offset S``, the camera yaml's time_offset_s (was ignored), bad values, auto."""
    f = write_inputs(sim_drive, tmp_path)
    out = tmp_path / "o"
    assert vio_fuse.main(fuse_args(f, out, "--time-offset", "0.05", "--no-plots")) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo_time_offset_s"] == pytest.approx(0.05)
    t_vo = read_tum(f["vo"]).t_ns
    t_out = read_tum(out / "trajectory.tum").t_ns
    assert np.isin(t_vo[100:110] + 50_000_000, t_out).all()  # fused at the moved stamps
    cam = read_camera_yaml(f["cam"])
    cam.time_offset_s = -0.02
    write_camera_yaml(f["cam"], cam)
    assert vio_fuse.main(fuse_args(f, out, "--no-plots")) == 0
    assert json.loads((out / "metrics.json").read_text())["vo_time_offset_s"] == -0.02
    for bad, says in (("abc", "neither a number"), ("11", "not a camera-IMU offset")):
        args = fuse_args(f, tmp_path / "x", "--time-offset", bad)
        res = run_cli("vio_ros.tools.vio_fuse", *args)
        assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
    # the simulated drive turns too little to tell its clock: said, and the yaml's kept
    res = run_cli("vio_ros.tools.vio_fuse",
                  *fuse_args(f, out, "--time-offset", "auto", "--no-plots"))
    assert res.returncode == 0 and "not reliable; kept -0.0200 s" in res.stderr


def test_the_automatic_time_offset_is_estimated_and_applied_when_reliable() -> None:
    imu, truth = synthesize_imu(rotation_dance(30.0, 200.0, 0), ImuNoise(),
                                SynthOptions(rate_hz=200.0, seed=1))
    T_BS = forward_camera_T_BS()
    vo = simulate_vo(truth, T_BS, VoSimOptions(scale=2.0, seed=2))
    vo.t_ns = vo.t_ns - 70_000_000  # stamped 70 ms early
    inputs = FusionInputs(imu, vo, CameraConfig(T_BS=T_BS), ImuNoise(), truth)
    moved = resolve_time_offset(inputs, "auto")
    assert moved.vo_time_offset_s == pytest.approx(0.07, abs=0.002)
    assert np.abs(moved.vo.t_ns - (vo.t_ns + 70_000_000)).max() < 2_000_000


def test_vio_fuse_rejects_a_truth_that_misses_the_vo(sim_drive: FusionInputs,
                                                     tmp_path: Path) -> None:
    f = write_inputs(sim_drive, tmp_path)
    gt = read_tum(f["gt"])
    gt.t_ns = gt.t_ns + 10**12
    write_tum(f["gt"], gt)
    res = run_cli("vio_ros.tools.vio_fuse", *fuse_args(f, tmp_path / "out"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "ground truth and VO overlap by fewer than 3 VO poses" in res.stderr
    assert not (tmp_path / "out").exists()


def test_a_parameter_files_camera_section() -> None:
    from vio_ros.core.io.errors import DataError
    from vio_ros.tools.common import camera_from_parameters

    cam = camera_from_parameters({"resolution": [752, 480], "intrinsics": [458, 457, 367, 248],
                                  "distortion": [-0.28, 0.07, 0.0, 0.0],
                                  "distortion_model": "radtan",
                                  "T_BS": np.eye(4).ravel().tolist()}, "p.yaml")
    assert cam.resolution == (752, 480)
    np.testing.assert_allclose(cam.intrinsics, [458, 457, 367, 248])
    np.testing.assert_allclose(cam.distortion, [-0.28, 0.07, 0.0, 0.0])
    with pytest.raises(DataError, match=r"p\.yaml: camera: T_BS needs 16 numbers"):
        camera_from_parameters({"T_BS": [1, 2, 3]}, "p.yaml")
    T = np.eye(4)
    T[0, 3] = 1e300  # a lever arm no rig has
    for bad, says in (({"T_BS": T.ravel().tolist()}, r"camera.T_BS: translation of 1e\+300 m"),
                      ({"T_BS": (2 * np.eye(4)).ravel().tolist()}, "not a rotation matrix"),
                      ({"T_BS": [1.0] + [0.0] * 15}, "not a rotation matrix"),
                      ({"T_BS": np.diag([1.0, 1, 1, 0]).ravel().tolist()},
                       r"last row is \[0.0, 0.0, 0.0, 0.0\]"),
                      ({"intrinsics": [0, 457, 367, 248]}, "camera.intrinsics"),
                      ({"intrinsics": [458, float("nan"), 367, 248]}, "camera.intrinsics"),
                      ({"distortion": [float("inf"), 0, 0, 0]}, "camera.distortion: NaN"),
                      ({"resolution": [752, 0]}, r"camera.resolution: \[752, 0\]")):
        with pytest.raises(DataError, match=says):
            camera_from_parameters(bad, "p.yaml")
    T[0, 3] = 100.0  # the largest lever arm taken
    assert camera_from_parameters({"T_BS": T.ravel().tolist()}, "p.yaml").T_BS[0, 3] == 100.0
