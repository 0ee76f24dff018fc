"""
vio_calibrate: the camera-IMU time offset, camera rotation and focal length from a recording.

Reads a EuRoC/ASL folder (images and IMU), tracks corners between consecutive frames, and fits
the gyro's rotations to the images' (vio_ros.core.calibration): the time offset (t_imu = t_cam +
time_offset_s), the camera's rotation in the IMU frame (``T_BS``; its translation is kept) and fx,
fy (their ratio and the principal point kept). Writes a camera yaml that ``vio_run --camera-config``
takes, and ``calibration.json`` beside it (the figures, the pairs used, the fit residual).
Needs motion that rotates about at least two axes; rotation-dominant stretches (a far scene, or a
sensor turned on the spot) give the focal length.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from vio_ros.core.calibration import CalibrationOptions, calibrate, track_pairs
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.euroc import read_euroc_dataset
from vio_ros.core.io.formats import read_camera_yaml, write_camera_yaml
from vio_ros.core.vio import image_rotation_lookup
from vio_ros.tools.args import finite_float
from vio_ros.tools.common import cli, read_covering_orientation, write_json


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_calibrate", description=__doc__)
    p.add_argument("--dataset", required=True, help="EuRoC/ASL folder with cam0/ and imu0/")
    p.add_argument("--camera-config", help="starting camera yaml (default: the dataset's)")
    p.add_argument("--max-offset", type=finite_float, default=0.2,
                   help="search the time offset within +- this [s]")
    p.add_argument("--no-focal", action="store_true", help="keep the focal length")
    p.add_argument("--image-orientation", metavar="IORI.csv",
                   help="an electronically stabilised video's per-frame rotation from camera "
                        "body to image (GoPro IORI: t[ns],frame,q_w,q_x,q_y,q_z): the images' "
                        "rotations are turned back into the camera body's before the fit")
    p.add_argument("--out", required=True, help="camera yaml to write")
    return p


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle [deg] of a rotation matrix."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if not 0.0 < args.max_offset <= 1.0:
        raise DataError("--max-offset", "must be in (0, 1] s")
    ds = read_euroc_dataset(args.dataset)
    base = read_camera_yaml(args.camera_config) if args.camera_config else ds.camera
    lookup = None
    if args.image_orientation:
        lookup = image_rotation_lookup(
            read_covering_orientation(args.image_orientation, ds.frame_ns, "vio_calibrate"), 0)
    pairs = track_pairs(ds.images(), ds.frame_ns, image_rotation=lookup)
    result = calibrate(pairs, ds.imu, base, CalibrationOptions(
        max_offset_s=args.max_offset, estimate_focal=not args.no_focal))
    if result.pairs < 10:
        raise DataError(args.dataset, f"only {result.pairs} frame pairs rotate enough to "
                                      "calibrate (turn the camera about two axes or more)")
    cam = result.camera(base) if result.reliable else base
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_camera_yaml(out, cam, comment=f"vio_calibrate from {args.dataset}")
    change = rotation_angle_deg(base.T_BS[:3, :3].T @ result.R_IC)
    report = {
        "dataset": str(args.dataset), "time_offset_s": result.time_offset_s,
        "T_BS": cam.T_BS.tolist(), "rotation_change_deg": change,
        "fx": result.fx, "fy": result.fy, "focal_change": result.fx / float(base.intrinsics[0]),
        "pairs": result.pairs, "rotation_pairs": result.rotation_pairs,
        "residual_deg": result.residual_deg, "relative_residual": result.relative_residual,
        "reliable": result.reliable, "rotation_observable": result.rotation_observable,
        "axis_ratio": result.axis_ratio, "written": "estimate" if result.reliable else "input",
        "image_orientation": args.image_orientation,
        "history": result.history}
    write_json(out.with_name(out.stem + "_calibration.json"), report)
    print(f"vio_calibrate: {len(pairs)} frame pairs ({result.pairs} rotating, "
          f"{result.rotation_pairs} rotation-dominant): time offset "
          f"{1e3 * result.time_offset_s:+.2f} ms (t_imu = t_cam + offset), rotation changed by "
          f"{change:.2f} deg, fx {result.fx:.1f} px ({100 * (report['focal_change'] - 1):+.1f} "
          f"%), residual {result.residual_deg:.3f} deg per pair "
          f"({100 * result.relative_residual:.0f} % of the rotation) -> {out}")
    if not result.rotation_observable:
        print("vio_calibrate: the motion turns about one axis only: the rotation was turned "
              "to align that axis and kept about it", file=sys.stderr)
    if not result.reliable:
        print("vio_calibrate: warning: the images do not rotate with the gyro (relative "
              f"residual {result.relative_residual:.2f}; a stabilised video?): {out} holds the "
              "input camera unchanged, the estimates are in the json only"
              + ("" if args.image_orientation else "; --image-orientation undoes GoPro's"),
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
