"""
vio_run: the whole pipeline offline: monocular VO + ESKF on a EuRoC/ASL folder.

Runs the same VisualOdometry and FusionPipeline classes the node uses, deterministically and as
fast as the CPU allows (IMU samples and frames in stamp order, one thread). Writes what vio_fuse
writes (trajectory.tum, scale.csv, metrics.json, plots) plus vo.tum (the raw VO camera poses, VO
units) and the VO statistics in metrics.json (key "vo").
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vio_ros.core.eskf import ImuSample
from vio_ros.core.evaluation.fusion import (
    FusionInputs,
    FusionResult,
    fused_span,
    metrics,
    scale_diagnostics,
    true_scale,
)
from vio_ros.core.evaluation.plots import fusion_plots
from vio_ros.core.evaluation.truth import gyro_disagreement
from vio_ros.core.evaluation.vo import drift_rates, increment_noise, sim3_ate, unit_stability
from vio_ros.core.geometry import rot_to_quat, so3_log
from vio_ros.core.imu_noise import check_noise
from vio_ros.core.io.bag import BagTopics, read_bag_dataset
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.euroc import EurocDataset, read_euroc_dataset
from vio_ros.core.io.formats import (
    CameraConfig,
    read_camera_yaml,
    read_imu_yaml,
    write_tum,
)
from vio_ros.core.io.kitti import is_kitti_folder, read_kitti_dataset
from vio_ros.core.options import ImuNoise, PipelineOptions, apply_overrides
from vio_ros.core.pipeline import Phase
from vio_ros.core.trajectory import Trajectory
from vio_ros.core.vio import VisualInertialOdometry, image_rotation_lookup
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.odometry import VisualOdometry, VoResult, VoState
from vio_ros.tools.args import finite_float, initial_scale
from vio_ros.tools.common import (
    PrintOptions,
    camera_from_parameters,
    cli,
    load_options,
    node_parameters,
    print_truth_notes,
    read_covering_orientation,
    write_json,
    write_outputs,
)
from vio_ros.tools.vio_fuse import summary_line, warn_started_at_end


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_run", description=__doc__)
    p.add_argument("--dataset", required=True,
                   help="EuRoC/ASL folder (holding mav0/ or cam0/), a KITTI odometry folder "
                        "(image_0/, calib.txt, times.txt; no IMU: the VO runs alone), or a "
                        "rosbag2 directory")
    p.add_argument("--camera-config", help="camera yaml (T_BS: camera in the IMU, intrinsics, "
                                           "distortion) replacing the dataset's; for a bag, "
                                           "default: the --config file's camera.*")
    p.add_argument("--imu-config", help="bag input: Kalibr imu.yaml (default: the --config "
                                        "file's imu.*, else the defaults)")
    p.add_argument("--imu-topic", default="/imu/data")
    p.add_argument("--image-topic", default="/camera/image_raw")
    p.add_argument("--camera-info-topic", default="/camera/camera_info")
    p.add_argument("--gt-topic", default="/ground_truth/odometry",
                   help="bag input: nav_msgs/Odometry ground truth (if present)")
    p.add_argument("--config", help="YAML with 'filter:', 'init:' and 'vo:' option sections")
    p.add_argument("--start", type=finite_float, default=0.0, help="skip this many seconds [s]")
    p.add_argument("--duration", type=finite_float, help="process this many seconds [s]")
    p.add_argument("--initial-scale", type=initial_scale, default=None,
                   help="lambda0 [VO units per metre], or 'auto' (default: the config's)")
    p.add_argument("--imu-noise", choices=["config", "auto"], default="config",
                   help="config: the configured IMU noise (the data's white-noise density is "
                        "measured and reported); auto: where the data contradict it (above 2x "
                        "the configured density x filter.imu_noise_inflation), use the data's")
    p.add_argument("--no-gyro-prior", action="store_true",
                   help="do not give the VO the gyro rotation between frames")
    p.add_argument("--image-orientation", metavar="CSV",
                   help="electronically stabilised video: the per-frame rotation from camera "
                        "body to image (GoPro IORI: t[ns],frame,q_w,q_x,q_y,q_z, camera clock); "
                        "undone on every VO pose and gyro prior")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--print-options", action=PrintOptions, help="print the default options")
    p.add_argument("--out", required=True)
    return p


def vo_trajectory(results: list[VoResult], map_id: int | None = None) -> Trajectory:
    """Tracked VO camera poses (all maps, or one) as a trajectory in VO units."""
    sel = [r for r in results if r.state is VoState.TRACKING and r.T_VC is not None
           and (map_id is None or r.map_id == map_id)]
    T = [r.T_VC for r in sel if r.T_VC is not None]
    return Trajectory(np.array([r.t_ns for r in sel], dtype=np.int64),
                      np.array([m[:3, 3] for m in T]).reshape(-1, 3),
                      np.array([rot_to_quat(m[:3, :3]) for m in T]).reshape(-1, 4))


def vo_maps_in_truth(results: list[VoResult], ds: EurocDataset) -> list[tuple[int, Trajectory]]:
    """(map id, its VO poses) for every VO map with at least 10 poses inside the truth."""
    if ds.gt is None:
        return []
    out = []
    for map_id in sorted({r.map_id for r in results if r.state is VoState.TRACKING}):
        traj = vo_trajectory(results, map_id)
        if int(np.sum((traj.t_ns >= ds.gt.t_ns[0]) & (traj.t_ns <= ds.gt.t_ns[-1]))) >= 10:
            out.append((map_id, traj))
    return out


def vo_ate_per_map(results: list[VoResult], ds: EurocDataset) -> float | None:
    """RMS VO position error over all maps, each aligned to the truth by its own Sim(3) [m]."""
    if ds.gt is None:
        return None
    maps = [traj for _, traj in vo_maps_in_truth(results, ds)]
    ate: float | None = sim3_ate(maps, ds.gt, ds.camera)["vo_ate_sim3_m"]
    return ate


def scale_error_all_maps(vio: VisualInertialOdometry, ds: EurocDataset, start_ns: int,
                         after_s: float = 20.0) -> dict[str, float | None]:
    """
    Return lambda's error from ``after_s`` after ``start_ns`` over every VO map.

    Each record is compared with the whole-run Sim(3) scale of the map its pose came from (a
    new map has a new unit).
    """
    out: dict[str, float | None] = {"max_scale_error_after_s_all_maps": None,
                                    "median_scale_error_after_s_all_maps": None}
    if ds.gt is None:
        return out
    map_of = {r.t_ns: r.map_id for r in vio.results if r.state is VoState.TRACKING}
    span = (int(ds.imu.t_ns[0]), int(ds.imu.t_ns[-1])) if len(ds.imu) else None
    lam = {m: true_scale(traj, ds.gt, ds.camera, span)
           for m, traj in vo_maps_in_truth(vio.results, ds)}
    errs = [abs(r.scale / lam[map_of[r.t_ns]] - 1.0) for r in vio.pipeline.records
            if not r.replayed and (r.t_ns - start_ns) * 1e-9 >= after_s
            and map_of.get(r.t_ns) in lam and math.isfinite(r.scale)]
    if errs:
        out["max_scale_error_after_s_all_maps"] = float(np.max(errs))
        out["median_scale_error_after_s_all_maps"] = float(np.median(errs))
    return out


def vo_statistics(vo: VisualOdometry, results: list[VoResult],
                  frame_s: list[float]) -> dict[str, Any]:
    """Tracked fraction, re-initialisations, maps found again, inliers, keyframes, timing."""
    st = vo.stats
    res = results
    first = next((k for k, r in enumerate(res) if r.state is VoState.TRACKING), None)
    after = res[first:] if first is not None else []
    ms = np.array(frame_s) * 1e3
    return {
        "frames": st.frames,
        "tracked_frames": st.tracked_frames,
        "tracked_fraction": st.tracked_frames / st.frames if st.frames else 0.0,
        "tracked_fraction_after_init": (sum(r.state is VoState.TRACKING for r in after)
                                        / len(after) if after else 0.0),
        "first_tracked_s": ((res[first].t_ns - res[0].t_ns) * 1e-9 if first is not None
                            else None),
        "reinitializations": st.reinitializations,
        "lost": st.lost,
        "maps": len({r.map_id for r in res if r.state is VoState.TRACKING}),
        "mean_inliers": st.mean_inliers,
        "keyframes": st.keyframes,
        "relocalizations": st.relocalizations,
        "revived_points": st.revived_points,
        "ground_fits": st.ground_fits,
        "ground_log_correction": st.ground_log_correction,
        "ms_per_frame_mean": float(np.mean(ms)) if len(ms) else None,
        "ms_per_frame_median": float(np.median(ms)) if len(ms) else None,
        "ms_per_frame_p95": float(np.percentile(ms, 95)) if len(ms) else None,
        # the local BA's share of it (problem, solve, culling), and its time per run
        "ba_ms_per_run": st.ba_seconds * 1e3 / st.ba_runs if st.ba_runs else None,
        "ba_time_fraction": st.ba_seconds / float(np.sum(frame_s)) if len(ms) else None,
    }


def run_vo_only(ds: EurocDataset, options: PipelineOptions, progress: bool = True,
                skipped: list[Path] | None = None,
                ) -> tuple[VisualOdometry, list[VoResult], list[float]]:
    """
    Run the VO alone over every frame (a folder without IMU): VO, results, seconds per frame.

    ``skipped``: the unreadable frames' files are appended to it (passed over; see
    :meth:`EurocDataset.stamped_images`).
    """
    skipped = [] if skipped is None else skipped
    vo = VisualOdometry(CameraModel.from_config(ds.camera), options.vo)
    results: list[VoResult] = []
    frame_s: list[float] = []
    with tqdm(total=len(ds.frame_ns), desc="vio_run (VO only)", unit="frame",
              disable=not progress, mininterval=1.0) as bar:
        for t, image in ds.stamped_images(skipped):
            start = time.perf_counter()
            results.append(vo.process(image, t))
            frame_s.append(time.perf_counter() - start)
            bar.update(1)
    return vo, results, frame_s


def vo_only_metrics(vo: VisualOdometry, results: list[VoResult], frame_s: list[float],
                    ds: EurocDataset) -> dict[str, Any]:
    """metrics.json of a VO-only run: "vo" statistics, Sim(3) ATE and the unit vs the speed."""
    maps = [vo_trajectory(results, m) for m in
            sorted({r.map_id for r in results if r.state is VoState.TRACKING})]
    m: dict[str, Any] = {"mode": "vo_only", "vo": vo_statistics(vo, results, frame_s),
                         "camera": camera_summary(ds.camera)}
    duration = (ds.frame_ns[-1] - ds.frame_ns[0]) * 1e-9
    total = sum(frame_s)
    m["realtime_factor"] = duration / total if total > 0 else None
    if ds.gt is not None:
        m.update(sim3_ate(maps, ds.gt, ds.camera))
        if maps:  # the last map's (the one a filter would be fusing)
            m.update(drift_rates(maps[-1], ds.gt, ds.camera))
            m.update(increment_noise(maps[-1], ds.gt, ds.camera))
    if ds.speed is not None:
        m["vo"]["unit_vs_speed"] = unit_stability(maps, ds.speed)
        t0, t1 = ds.frame_ns[0], ds.frame_ns[-1]
        m["speed_path_length_m"] = ds.speed.distance(t0, t1)
    return m


def main_vo_only(ds: EurocDataset, options: PipelineOptions, out: Path, progress: bool) -> int:
    """vio_run on a folder without IMU: vo.tum and metrics.json; exit 0."""
    skipped: list[Path] = []
    vo, results, frame_s = run_vo_only(ds, options, progress, skipped)
    m = vo_only_metrics(vo, results, frame_s, ds)
    m.update(report_skipped(skipped, len(ds.frame_ns)))
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "vo.tum", vo_trajectory(results))
    write_json(out / "metrics.json", m)
    v = m["vo"]
    line = (f"vio_run: VO only (no IMU in {ds.root}): {v['frames']} frames, tracked "
            f"{100 * v['tracked_fraction']:.1f} % in {v['maps']} map(s), "
            f"{v['ms_per_frame_mean']:.1f} ms/frame mean, {m['realtime_factor']:.1f}x real time")
    if m.get("vo_ate_sim3_m") is not None:
        line += (f"; Sim(3) ATE {m['vo_ate_sim3_m']:.3f} m = "
                 f"{m['vo_ate_sim3_pct_of_path']:.2f} % of {m['vo_path_length_m']:.1f} m")
    u = v.get("unit_vs_speed")
    if u and u["unit_max_deviation"] is not None:
        line += (f"; unit vs speed within {100 * u['unit_max_deviation']:.1f} % of its mean "
                 f"({u['unit_windows']} windows of {u['unit_window_s']:g} s)")
    print(line + f" -> {out}")
    if v["tracked_frames"] == 0:
        print("vio_run: warning: the VO never initialised", file=sys.stderr)
    return 0


def run(ds: EurocDataset, options: PipelineOptions, use_gyro_prior: bool = True,
        progress: bool = True, image_orientation: Trajectory | None = None,
        skipped: list[Path] | None = None) -> tuple[VisualInertialOdometry, float]:
    """
    Feed every IMU sample and frame in stamp order; return the run and its wall time [s].

    One thread processes (deterministic); a reader thread decodes the next frames meanwhile.
    ``image_orientation``: a stabilised video's per-frame camera-to-image rotation (IORI).
    ``skipped``: the unreadable frames' files are appended to it (passed over, the IMU goes
    on; see :meth:`EurocDataset.stamped_images`).
    """
    skipped = [] if skipped is None else skipped
    off_ns = round(ds.camera.time_offset_s * 1e9)  # frames onto the IMU clock
    lookup = image_rotation_lookup(image_orientation, off_ns) \
        if image_orientation is not None else None
    vio = VisualInertialOdometry(options, ds.noise, ds.camera, use_gyro_prior, lookup)
    imu_t = ds.imu.t_ns.tolist()
    j = 0
    start = time.perf_counter()
    with tqdm(total=len(ds.frame_ns), desc="vio_run", unit="frame", disable=not progress,
              mininterval=1.0) as bar:
        for t_cam, image in ds.stamped_images(skipped):
            t = t_cam + off_ns
            while j < len(imu_t) and imu_t[j] <= t:
                vio.add_imu(ImuSample(imu_t[j], ds.imu.w[j], ds.imu.a[j]))
                j += 1
            vio.add_image(image, t)
            bar.update(1)
        while j < len(imu_t):
            vio.add_imu(ImuSample(imu_t[j], ds.imu.w[j], ds.imu.a[j]))
            j += 1
    vio.pipeline.finish()  # the recording ends: a short clip's alignment is taken as it is
    return vio, time.perf_counter() - start


def evaluate(vio: VisualInertialOdometry, ds: EurocDataset,
             runtime_s: float) -> tuple[dict[str, Any], FusionResult, FusionInputs, float | None]:
    """
    metrics.json content: the fusion metrics plus "vo".

    The scale metrics are those of the VO's last map (lambda is per map; after a
    re-initialisation the first maps' lambda no longer applies), its true lambda from its own
    poses; the trajectory metrics cover the whole run.
    """
    tracked = [r for r in vio.results if r.state is VoState.TRACKING]
    last = tracked[-1].map_id if tracked else None
    vo = vo_trajectory(vio.results, last)
    gt = ds.gt
    if gt is not None and (len(vo) < 3 or int(np.sum((vo.t_ns >= gt.t_ns[0])
                                                     & (vo.t_ns <= gt.t_ns[-1]))) < 3):
        gt = None
    inputs = FusionInputs(ds.imu, vo, ds.camera, ds.noise, gt, "imu0", "vo")
    result = FusionResult(vio.pipeline.records, vio.pipeline, runtime_s, vo)
    m = metrics(result, inputs, int(vo.t_ns[0]) if last is not None and last > 0 and len(vo)
                else None)
    m["scale_map_id"] = last
    lam = true_scale(vo, gt, ds.camera, fused_span(inputs)) if gt is not None else None
    m["vo"] = vo_statistics(vio.vo, vio.results, vio.timing.vo_s)
    m["camera"] = camera_summary(ds.camera)
    duration = (ds.frame_ns[-1] - ds.frame_ns[0]) * 1e-9
    m["realtime_factor"] = duration / runtime_s if runtime_s > 0 else None
    if gt is not None and m.get("path_length_m"):
        m["ate_se3_pct_of_path"] = 100 * m["ate_se3_m"] / m["path_length_m"]
        m["vo_ate_sim3_all_maps_m"] = vo_ate_per_map(vio.results, ds)
        m["vo_ate_sim3_pct_of_path"] = 100 * m["vo_ate_sim3_all_maps_m"] / m["path_length_m"]
        pipe = vio.pipeline
        start = max(pipe.init_ns or 0, int(vo.t_ns[0]))
        m.update(scale_diagnostics(pipe.records, vo, gt, ds.camera, start))
        m.update(drift_rates(vo, gt, ds.camera))
        m.update(increment_noise(vo, gt, ds.camera))
        m.update(scale_error_all_maps(vio, ds, pipe.init_ns or start))
        m.update(gyro_disagreement(ds.imu, gt))  # a render's images follow gt, its IMU may not
    return m, result, inputs, lam


def camera_summary(cam: CameraConfig) -> dict[str, Any]:
    """Return the camera calibration a run used: intrinsics, model, offset, rotation."""
    R = cam.T_BS[:3, :3]
    return {"fx": float(cam.intrinsics[0]), "fy": float(cam.intrinsics[1]),
            "cx": float(cam.intrinsics[2]), "cy": float(cam.intrinsics[3]),
            "distortion_model": cam.distortion_model,
            "distortion": [float(v) for v in cam.distortion],
            "time_offset_s": cam.time_offset_s,
            "R_IC_rotvec_rad": [float(v) for v in so3_log(R)],
            "p_IC_m": [float(v) for v in cam.T_BS[:3, 3]]}


def report_skipped(skipped: list[Path], frames: int) -> dict[str, Any]:
    """
    Warn of the frames passed over as unreadable; return their metrics.json entries.

    ``unreadable_frames``: how many; ``unreadable_frame_files``: the first ten of them.
    """
    if not skipped:
        return {}
    names = ", ".join(str(p) for p in skipped[:3]) + (", ..." if len(skipped) > 3 else "")
    print(f"vio_run: warning: {len(skipped)} of {frames} frames could not be read (missing, "
          f"empty, truncated or not an image) and were passed over: {names}", file=sys.stderr)
    return {"unreadable_frames": len(skipped),
            "unreadable_frame_files": [str(p) for p in skipped[:10]]}


def warn_unreadable(ds: EurocDataset) -> dict[str, int]:
    """
    Warn per topic of a damaged bag (messages listed but unreadable); return those counts.

    Also warns of the IMU messages the bag reader left out as unusable (``imu_dropped``).
    """
    damaged: dict[str, int] = dict(getattr(ds, "unreadable", {}))
    for topic, n in damaged.items():
        print(f"vio_run: warning: {ds.root}: {topic}: {n} of the messages metadata.yaml lists "
              "could not be read or decoded (the bag is damaged); running on the rest",
              file=sys.stderr)
    dropped = int(getattr(ds, "imu_dropped", 0))
    if dropped:
        print(f"vio_run: warning: {ds.root}: {dropped} IMU messages left out (a value not "
              "finite or beyond an IMU's range, or a stamp that does not increase)",
              file=sys.stderr)
    return damaged


def open_dataset(args: argparse.Namespace) -> EurocDataset:
    """Open a EuRoC folder, or a rosbag2 directory with the sensors from the configs."""
    root = Path(args.dataset)
    if is_kitti_folder(root):
        ds = read_kitti_dataset(root)
        if args.camera_config:
            ds.camera = read_camera_yaml(args.camera_config)
        return ds
    if not (root / "metadata.yaml").is_file():
        ds = read_euroc_dataset(root)
        if args.camera_config:
            ds.camera = read_camera_yaml(args.camera_config)
        return ds
    params = node_parameters(args.config) if args.config else {}
    if args.camera_config:
        camera = read_camera_yaml(args.camera_config)
    else:
        camera = camera_from_parameters(params.get("camera", {}), args.config or "--config")
    noise = read_imu_yaml(args.imu_config) if args.imu_config else ImuNoise()
    if not args.imu_config and isinstance(params.get("imu"), dict):
        apply_overrides(noise, params["imu"], f"{args.config}: imu")
        noise.validate()
    topics = BagTopics(args.imu_topic, args.image_topic, args.camera_info_topic, args.gt_topic)
    return read_bag_dataset(root, camera, noise, topics)


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    options = load_options(args.config)
    if args.initial_scale is not None:  # 0.0 for 'auto' (tools.args.initial_scale)
        options.init.initial_scale = args.initial_scale
    if args.start < 0 or (args.duration is not None and args.duration <= 0):
        raise DataError("--start/--duration", "start must be >= 0 and duration > 0")
    ds = open_dataset(args).window(args.start, args.duration)
    damaged = warn_unreadable(ds)
    if not ds.has_imu:
        return main_vo_only(ds, options, Path(args.out), not args.quiet)
    noise_check = check_noise(ds.imu, ds.noise, options.filter.imu_noise_inflation)
    adopted = noise_check is not None and noise_check.contradicted and args.imu_noise == "auto"
    if noise_check is not None and noise_check.contradicted:
        print(f"vio_run: the IMU data are noisier than configured: gyro "
              f"{noise_check.gyro_density:.2e} rad/s/sqrt(Hz) (configured x inflation "
              f"{noise_check.gyro_configured:.2e}), accel {noise_check.accel_density:.2e} "
              f"m/s^2/sqrt(Hz) ({noise_check.accel_configured:.2e})"
              + ("; using the data's" if adopted else "; --imu-noise auto would use them"),
              file=sys.stderr)
    if adopted and noise_check is not None:
        ds.noise = noise_check.adopted(ds.noise, options.filter.imu_noise_inflation)
    orientation = read_covering_orientation(args.image_orientation, ds.frame_ns, "vio_run") \
        if args.image_orientation else None
    skipped: list[Path] = []
    vio, runtime = run(ds, options, not args.no_gyro_prior, not args.quiet, orientation,
                       skipped)
    m, result, inputs, lam = evaluate(vio, ds, runtime)
    m.update(report_skipped(skipped, len(ds.frame_ns)))
    if orientation is not None:
        m["image_orientation"] = {"file": str(args.image_orientation),
                                  "samples": len(orientation)}
    if damaged:
        m["bag_unreadable_messages"] = damaged
    dropped = int(getattr(ds, "imu_dropped", 0))  # a bag's (BagDataset)
    if dropped:
        m["bag_imu_dropped"] = dropped
    if noise_check is not None:
        m["imu_noise_from_data"] = dataclasses.asdict(noise_check) | {
            "adopted": adopted, "used": dataclasses.asdict(ds.noise)}
    out = Path(args.out)
    write_outputs(out, result, m)
    write_tum(out / "vo.tum", vo_trajectory(vio.results))
    if not args.no_plots:
        fusion_plots(result, inputs, out, lam)
    v = m["vo"]
    print(f"vio_run: {v['frames']} frames, VO tracked {100 * v['tracked_fraction']:.1f} % "
          f"({v['reinitializations']} re-initialisations, {v['relocalizations']} maps found "
          f"again, {v['mean_inliers']:.0f} inliers), "
          f"{v['ms_per_frame_median']:.1f} ms/frame median, "
          f"{m['realtime_factor']:.1f}x real time")
    print(summary_line(m, lam).replace("vio_fuse", "vio_run") + f" -> {out}")
    print_truth_notes("vio_run", m, options.filter)
    warn_started_at_end("vio_run", vio.pipeline)
    if vio.pipeline.phase is not Phase.RUNNING:
        held = len(vio.pipeline.standstill_records)
        if held:
            if m["vo"]["tracked_frames"] == 0:
                print(f"vio_run: the VO never initialised (no motion); the filter held the "
                      f"standstill with {held} zero-velocity updates, drift "
                      f"{1000 * m['standstill_drift_m']:.1f} mm")
                return 0
            print(f"vio_run: warning: the VO tracked but its motion never allowed the VO-IMU "
                  f"alignment; only the standstill ({held} zero-velocity updates) has an "
                  "estimate", file=sys.stderr)
            return 1
        print(f"vio_run: warning: the filter never initialised ({vio.pipeline.phase.value})",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
