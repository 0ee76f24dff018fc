"""Shared CLI plumbing: input loading, option files, error reporting."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.distortion import check_distortion, distortion_model
from vio_ros.core.evaluation.fusion import (
    FusionInputs,
    FusionResult,
    check_overlap,
    on_imu_clock,
    with_vo_clock,
)
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import (
    MAX_TIME_OFFSET_S,
    CameraConfig,
    atomic_write,
    load_yaml,
    read_camera_yaml,
    read_euroc_imu,
    read_imu_yaml,
    read_trajectory,
    transform_problem,
    write_tum,
)
from vio_ros.core.options import FilterOptions, OptionsError, PipelineOptions, apply_overrides
from vio_ros.core.threads import limit_blas_threads
from vio_ros.core.trajectory import Trajectory


def cli(fn: Callable[[list[str] | None], int], prog: str | None = None) -> Callable[..., int]:
    """
    Turn input errors into one clear line on stderr and exit code 2 (no traceback).

    ``prog`` names the program in that line (default: ``fn``'s module, which for a script run
    with ``python -m`` is ``__main__``: the bench scripts pass theirs).

    Ctrl-C exits 130 with one line, and running out of memory (a window or duration far
    beyond the machine) exits 1 with numpy's account of the allocation. BLAS runs on one thread
    (:func:`vio_ros.core.threads.limit_blas_threads`).
    """

    @functools.wraps(fn)
    def wrapper(argv: list[str] | None = None) -> int:
        name = prog or fn.__module__.rsplit(".", 1)[-1]
        limit_blas_threads()
        try:
            return fn(argv)
        except (DataError, OptionsError) as exc:
            print(f"{name}: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"{name}: interrupted", file=sys.stderr)
            return 130
        except MemoryError as exc:  # an input far larger than the machine (numpy says how much)
            print(f"{name}: error: out of memory: {exc or 'an allocation failed'}",
                  file=sys.stderr)
            return 1

    return wrapper


def add_input_args(p: argparse.ArgumentParser) -> None:
    """Add the IMU / VO / sensor / truth arguments shared by vio_fuse and vio_sweep."""
    p.add_argument("--imu", required=True, help="EuRoC/ASL IMU CSV")
    p.add_argument("--vo", required=True, help="VO camera poses (VO units)")
    p.add_argument("--vo-format", choices=["tum", "kitti"], default="tum")
    p.add_argument("--vo-times", help="times file for --vo-format kitti")
    p.add_argument("--vo-duplicates", choices=["error", "last"], default="last",
                   help="VO rows with equal stamps: keep the last (default) or fail")
    p.add_argument("--imu-config", required=True, help="Kalibr-style imu.yaml (noise)")
    p.add_argument("--camera-config", help="camera yaml with T_BS (default: identity)")
    p.add_argument("--time-offset", default=None, metavar="S|auto",
                   help="the VO's clock: t_imu = t_vo + S seconds, or 'auto' to estimate it from "
                        "the VO's rotation against the gyro (default: the camera yaml's "
                        "time_offset_s, else 0)")
    p.add_argument("--gt", help="ground truth: body (IMU) pose")
    p.add_argument("--gt-format", choices=["tum", "kitti", "euroc"])
    p.add_argument("--gt-times", help="times file for --gt-format kitti")
    p.add_argument("--config", help="YAML with 'filter:', 'init:' and 'vo:' option sections")
    p.add_argument("--print-options", action=PrintOptions,
                   help="print every option (after --config, if given before) and exit")
    p.add_argument("--out", required=True, help="output directory")


class PrintOptions(argparse.Action):
    """``--print-options``: print the option set (defaults, or with ``--config``) and exit."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        from vio_ros.core.options import to_yaml

        config = getattr(namespace, "config", None)
        try:
            print(to_yaml(load_options(config)), end="")
        except (DataError, OptionsError) as exc:
            parser.exit(2, f"{parser.prog}: error: {exc}\n")
        parser.exit(0)


def _read_yaml(path: str) -> Any:
    """Parse a YAML file ({} when empty; DataError naming it, and the line, when unreadable)."""
    return load_yaml(path) or {}


def _ros_parameters(data: Any) -> dict[str, Any] | None:
    """Return the ``ros__parameters`` of a parsed ROS 2 parameter file; None if it is not one."""
    if isinstance(data, dict) and len(data) == 1:
        inner = next(iter(data.values()))
        if isinstance(inner, dict) and "ros__parameters" in inner:
            params = inner["ros__parameters"]
            return dict(params) if isinstance(params, dict) else {}
    return None


def node_parameters(path: str) -> dict[str, Any]:
    """Read the ``ros__parameters`` of a ROS 2 parameter file ({} for a plain --config)."""
    return _ros_parameters(_read_yaml(path)) or {}


def camera_from_parameters(cam: dict[str, Any], where: str) -> CameraConfig:
    """Build the camera from a parameter file's ``camera`` section (T_BS, intrinsics, ...)."""
    cfg = CameraConfig()
    try:
        if "T_BS" in cam:
            cfg.T_BS = np.asarray(cam["T_BS"], dtype=np.float64).reshape(4, 4)
        if "intrinsics" in cam:
            cfg.intrinsics = np.asarray(cam["intrinsics"], dtype=np.float64).reshape(4)
        if "distortion" in cam:
            cfg.distortion = np.asarray(cam["distortion"], dtype=np.float64).ravel()
        if "resolution" in cam:
            w, h = (int(v) for v in cam["resolution"])
            cfg.resolution = (w, h)
        if "distortion_model" in cam:
            cfg.distortion_model = distortion_model(str(cam["distortion_model"]),
                                                    f"{where}: camera.distortion_model")
        check_distortion(cfg.distortion_model, cfg.distortion, f"{where}: camera.distortion")
    except (TypeError, ValueError):
        raise DataError(where, "camera: T_BS needs 16 numbers, intrinsics 4, resolution 2") \
            from None
    problem = transform_problem(cfg.T_BS)
    if problem is not None:
        raise DataError(where, f"camera.T_BS: {problem}")
    if "intrinsics" in cam and not (np.all(np.isfinite(cfg.intrinsics))
                                    and min(cfg.intrinsics[0], cfg.intrinsics[1]) > 0.0):
        raise DataError(where, f"camera.intrinsics: {cfg.intrinsics.tolist()}: needs finite "
                               "numbers with fx, fy > 0")
    if "distortion" in cam and not np.all(np.isfinite(cfg.distortion)):
        raise DataError(where, "camera.distortion: NaN or Inf")
    if "resolution" in cam and min(cfg.resolution) <= 0:
        raise DataError(where, f"camera.resolution: {list(cfg.resolution)}: must be > 0")
    return cfg


def core_sections(data: dict[str, Any]) -> dict[str, Any]:
    """
    Take the option sections out of a ``--config`` mapping.

    A ROS 2 parameter file (``vio_node: ros__parameters: ...``, as config/euroc.yaml) works
    too: only its option sections are taken, its node-only parameters (camera, imu, topics) are
    left to the node.
    """
    params = _ros_parameters(data)
    if params is None:
        return data
    sections = {f.name for f in dataclasses.fields(PipelineOptions)}
    return {k: v for k, v in params.items() if k in sections}


def load_options(path: str | None) -> PipelineOptions:
    """Build PipelineOptions from the defaults overridden by a YAML file."""
    options = PipelineOptions()
    if path is None:
        return options
    data = _read_yaml(path)
    if not isinstance(data, dict):
        raise DataError(path, "expected a mapping with 'filter', 'init' and/or 'vo' sections")
    data = core_sections(data)
    apply_overrides(options, data, path)
    options.validate()
    return options


def load_inputs(args: argparse.Namespace) -> FusionInputs:
    """Read every input named on the command line (errors name the file and line)."""
    imu = read_euroc_imu(args.imu)
    if args.vo_format == "kitti" and not args.vo_times:
        raise DataError(args.vo, "--vo-format kitti needs --vo-times")
    vo = read_trajectory(args.vo, args.vo_format, args.vo_times, duplicates=args.vo_duplicates)
    noise = read_imu_yaml(args.imu_config)
    camera = read_camera_yaml(args.camera_config) if args.camera_config else CameraConfig()
    gt: Trajectory | None = None
    if args.gt:
        fmt = args.gt_format or ("euroc" if args.gt.endswith(".csv") else "tum")
        gt = read_trajectory(args.gt, fmt, args.gt_times)
    inputs = FusionInputs(imu, vo, camera, noise, gt, imu_name=args.imu, vo_name=args.vo)
    inputs = resolve_time_offset(inputs, getattr(args, "time_offset", None))
    check_overlap(inputs)
    if gt is not None and int(np.sum((vo.t_ns >= gt.t_ns[0]) & (vo.t_ns <= gt.t_ns[-1]))) < 3:
        raise DataError(args.gt, "ground truth and VO overlap by fewer than 3 VO poses")
    return inputs


def resolve_time_offset(inputs: FusionInputs, flag: str | None) -> FusionInputs:
    """
    Move the VO onto the IMU's clock as ``--time-offset`` says (see :func:`add_input_args`).

    ``auto``: :func:`with_vo_clock`, reported on stderr in one line; an estimate that is not
    reliable (a straight drive, too few poses) keeps the camera yaml's offset, with a warning.
    """
    if flag is None:
        return on_imu_clock(inputs, inputs.camera.time_offset_s)
    if flag != "auto":
        try:
            offset = float(flag)
        except ValueError:
            raise DataError("--time-offset", f"{flag!r} is neither a number of seconds nor "
                                             "'auto'") from None
        if not math.isfinite(offset) or abs(offset) > MAX_TIME_OFFSET_S:
            raise DataError("--time-offset", f"{flag} s is not a camera-IMU offset "
                                             f"(|offset| <= {MAX_TIME_OFFSET_S:g} s)")
        return on_imu_clock(inputs, offset)
    moved, est = with_vo_clock(inputs)
    if est is None:
        why = "too few rotating VO pose pairs inside the IMU's span"
    else:
        why = (f"VO clock: t_imu = t_vo {1e3 * est.time_offset_s:+.1f} ms "
               f"(std {1e3 * est.sigma_s:.1f} ms; {est.pairs} pose pairs turning "
               f"{est.rotation_deg:.0f} deg, residual {est.residual_deg:.3f} deg/pair)")
        if est.reliable:
            print(why, file=sys.stderr)
            return moved
        why += " is not reliable"
    print(f"warning: --time-offset auto: {why}; kept {inputs.camera.time_offset_s:+.4f} s",
          file=sys.stderr)
    return resolve_time_offset(inputs, None)


def write_outputs(out: Path, result: FusionResult, metrics: dict[str, Any]) -> None:
    """trajectory.tum, scale.csv and metrics.json (each written atomically)."""
    from vio_ros.core.evaluation.fusion import records_to_trajectory

    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum",
              records_to_trajectory(result.pipeline.standstill_records + result.records))
    with atomic_write(out / "scale.csv") as fh:
        fh.write("t_s,lambda,sigma_lambda,accepted,nis\n")
        for r in result.records:
            if r.replayed:
                continue
            fh.write(f"{r.t_ns // 1_000_000_000}.{r.t_ns % 1_000_000_000:09d},{r.scale:.9g},"
                     f"{r.scale_sigma:.9g},{int(r.accepted)},{r.nis:.6g}\n")
    write_json(out / "metrics.json", metrics)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically (NaN becomes null)."""
    with atomic_write(path) as fh:
        json.dump(jsonable(data), fh, indent=2)
        fh.write("\n")


def jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays and NaN to JSON-friendly values."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def read_covering_orientation(path: str, frame_ns: list[int] | NDArray[np.int64],
                              prog: str) -> Trajectory:
    """
    Read an image-orientation file (GoPro IORI) that must cover the frames (camera clock).

    Raises DataError naming the file when no frame has a sample within 20 ms (another clip's
    file); warns on stderr with the count when only some frames have none (those frames are
    then taken as unstabilised).
    """
    from vio_ros.core.io.formats import read_image_orientation
    from vio_ros.core.vio import image_rotation_lookup

    orientation = read_image_orientation(path)
    lookup = image_rotation_lookup(orientation, 0)
    missing = sum(lookup(int(t)) is None for t in frame_ns)
    if len(frame_ns) and missing == len(frame_ns):
        raise DataError(path, f"no sample within 20 ms of any frame (orientation "
                              f"{orientation.t_ns[0]}..{orientation.t_ns[-1]} ns, frames "
                              f"{frame_ns[0]}..{frame_ns[-1]} ns): another clip's?")
    if missing:
        print(f"{prog}: warning: {path} has no sample within 20 ms of {missing} of "
              f"{len(frame_ns)} frames: those are taken as unstabilised", file=sys.stderr)
    return orientation


def drift_note(prog: str, m: dict[str, Any], options: FilterOptions,
               factor: float = 2.0) -> str | None:
    """
    Say when the VO drifts faster than the filter assumes (metrics from a run with a truth).

    Compares ``m``'s ``vo_tilt_random_walk`` / ``vo_unit_random_walk``
    (:func:`vio_ros.core.evaluation.vo.drift_rates`) with ``options``'
    ``vision_rollpitch_random_walk`` / ``scale_random_walk``; None when neither measured rate
    is above ``factor`` x its configured one (or none was measured).
    """
    parts = []
    for key, what, name, configured, unit in (
            ("vo_tilt_random_walk", "its frame tilts", "vision_rollpitch_random_walk",
             options.vision_rollpitch_random_walk, "rad/sqrt(s)"),
            ("vo_unit_random_walk", "its unit walks", "scale_random_walk",
             options.scale_random_walk, "/sqrt(s)")):
        rate = m.get(key)
        if rate is not None and rate > factor * configured:
            parts.append(f"{what} {rate:.2e} {unit} (filter.{name} {configured:.2e})")
    if not parts:
        return None
    return (f"{prog}: the VO drifts faster than the filter assumes (measured against the "
            f"truth): " + ", ".join(parts))


def increment_note(prog: str, m: dict[str, Any], options: FilterOptions,
                   factor: float = 2.0) -> str | None:
    """
    Say when the VO's increments err otherwise than relative updates assume (with a truth).

    Only with ``filter.vo_relative`` (the default filter measures poses, not increments).
    Compares ``m``'s ``vo_increment_sigma_total_m`` / ``vo_increment_sigma_theta_rad``
    (:func:`vio_ros.core.evaluation.vo.increment_noise`) with the configured
    ``vo_increment_sigma_p`` (combined with ``vo_increment_sigma_rel`` at the median step) /
    ``vo_increment_sigma_theta``, either way by more than ``factor``; and says when ten
    increments' errors sum to more than ``factor`` x what white errors would (``sum_ratio``:
    a white noise then over-counts lambda's information). None when nothing is off.
    """
    if not options.vo_relative:
        return None
    parts = []
    step = m.get("vo_increment_step_median_m") or 0.0
    configured_p = math.hypot(options.vo_increment_sigma_p, options.vo_increment_sigma_rel * step)
    for key, what, configured, name in (
            ("vo_increment_sigma_total_m", "translation", configured_p,
             "vo_increment_sigma_p (+ _rel at the median step)"),
            ("vo_increment_sigma_theta_rad", "rotation", options.vo_increment_sigma_theta,
             "vo_increment_sigma_theta")):
        got = m.get(key)
        if got is not None and configured > 0.0 and not 1.0 / factor <= got / configured <= factor:
            parts.append(f"its increments' {what} errs {got:.3g} per axis (filter.{name} "
                         f"{configured:.3g})")
    ratio = m.get("vo_increment_sum_ratio")
    if ratio is not None and ratio > factor:
        parts.append(f"its increment errors are correlated: ten sum to {ratio:.1f}x what white "
                     f"errors would (lag 1: {m.get('vo_increment_lag1') or 0.0:.2f})")
    if not parts:
        return None
    return f"{prog}: measured against the truth, " + "; ".join(parts)


def noise_note(prog: str, m: dict[str, Any], factor: float = 2.0) -> str | None:
    """
    Say when the VO's poses scatter more than the filter's R allows (no truth needed).

    From ``m``'s innovation split (:meth:`vio_ros.core.pipeline.PipelineStats.innovation_summary`):
    the position or rotation residuals' RMS (mean over the axes) above ``factor`` x the
    ``sqrt R`` assumed, a NIS mean above 12 (6 dof), or over a fifth of the poses gated
    (``rejection_reasons``; the split counts the accepted ones only). Then the gate rejects
    good poses and lambda trusts them too much. None otherwise (an R wider than the residuals
    is the defaults' choice for VOs whose errors are correlated over seconds: see the README).
    """
    parts = []
    taken, gated = m.get("updates") or 0, (m.get("rejection_reasons") or {}).get("gated", 0)
    if gated > 0.2 * (taken + gated):
        parts.append(f"{gated} of {taken + gated} poses gated")
    rms, sqrt_r = m.get("innovation_rms") or [], m.get("innovation_sqrt_R") or []
    blocks = ((slice(0, 3), "position", "vo_sigma_p (x lambda)", 1.0, "VO units"),
              (slice(3, 6), "rotation", "vo_sigma_theta", 1e3, "mrad"))
    for sl, what, name, scale, unit in blocks if rms and sqrt_r else ():
        got, assumed = float(np.mean(rms[sl])), float(np.mean(sqrt_r[sl]))
        if got > factor * assumed:
            parts.append(f"{what} residuals {got * scale:.3g} {unit} RMS per axis against "
                         f"{assumed * scale:.3g} (filter.{name})")
    nis = m.get("nis_mean")
    if not parts and (nis is None or nis <= 12.0):
        return None
    return (f"{prog}: the VO's poses scatter more than the filter assumes: "
            + ("; ".join(parts) + "; " if parts else "")
            + f"NIS {nis if nis is not None else float('nan'):.2f} (6 when consistent; "
            f"position {m.get('nis_position_mean') or 0.0:.2f}, rotation "
            f"{m.get('nis_rotation_mean') or 0.0:.2f} of 3 each): the gate drops good poses "
            f"and lambda trusts them too much; widen filter.vo_sigma_p / vo_sigma_theta")


def print_truth_notes(prog: str, m: dict[str, Any], options: FilterOptions) -> None:
    """Print :func:`drift_note`, :func:`increment_note` and :func:`noise_note`, those that speak."""
    for note in (drift_note(prog, m, options), increment_note(prog, m, options),
                 noise_note(prog, m)):
        if note:
            print(note, file=sys.stderr)
