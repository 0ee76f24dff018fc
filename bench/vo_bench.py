"""
VO and whole-pipeline speed on a rendered 800x600 drive (20 Hz camera, 100 Hz IMU).

- ``vo_ms_per_frame_median``: VisualOdometry.process per frame (images preloaded);
- ``orb_ms_per_frame_median``: cv2.ORB(1000) detectAndCompute (OpenCV's other defaults) on the
  same frames, in the same run; ``vo_to_orb_ratio`` = the two medians' ratio;
- ``vo_reuse_ms_per_frame_median`` / ``_p95``: the VO with ``reuse_map_points`` (config/euroc.yaml);
- ``vo_ground_ms_per_frame_median`` / ``_p95``: the VO with config/malaga.yaml's VO section
  (``ground_scale``: a road plane fit and a map rescale at every keyframe);
- ``vo_reloc_lost_ms`` / ``vo_reloc_found_ms`` / ``vo_reloc_found``: two black frames at 75 %
  of the drive: the frames that lose the map, the frame that finds it again (``_relocalization``);
- ``pipeline_realtime_factor``: sequence duration / wall time of vio_run's loop (PNG decoding,
  VO, gyro prior, filter), single thread.
- ``real_<folder>_vo_ms_per_frame_mean`` / ``_orb_ms_per_frame_mean`` / ``_vo_to_orb_mean_ratio``:
  the same on the real KITTI 06, EISATS and GoPro frames (VIO_DATA_DIR), throughput (the mean over
  every frame, keyframes included), with the tracked fraction and maps of that run; the two
  timed frame by frame in turn, the ratio the median over 3 repeats (:func:`run_real`; with
  ``_min`` / ``_max``, the repeats' spread);
  ``real_<folder>_ba_ms_per_frame_mean`` / ``_ba_time_fraction``: the local BA's time per frame
  and its share of the VO's, in the fastest repeat.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.io.euroc import EurocDataset, read_euroc_dataset
from vio_ros.core.options import PipelineOptions
from vio_ros.core.threads import limit_blas_threads
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.odometry import VisualOdometry
from vio_ros.tools import vio_run, vio_simulate
from vio_ros.tools.common import load_options
from vio_ros.tools.datasets import REPO


def run(duration_s: float = 30.0) -> dict[str, float]:
    """Render the drive, time the VO, ORB and the pipeline (BLAS on one thread, as the tools)."""
    limit_blas_threads()
    with tempfile.TemporaryDirectory() as d:
        vio_simulate.main(["--duration", str(duration_s), "--imu-rate", "100", "--noise", "1.0",
                           "--seed", "7", "--out", d])
        ds = read_euroc_dataset(Path(d))
        images = [ds.image(k) for k in range(len(ds.frame_ns))]
        options = PipelineOptions()
        vo = VisualOdometry(CameraModel.from_config(ds.camera), options.vo)
        orb = cv2.ORB.create(nfeatures=1000)
        vo_ms, orb_ms = [], []
        for img, t in zip(images, ds.frame_ns):
            s = time.perf_counter()
            vo.process(img, t)
            vo_ms.append((time.perf_counter() - s) * 1e3)
            s = time.perf_counter()
            orb.detectAndCompute(img, None)
            orb_ms.append((time.perf_counter() - s) * 1e3)
        variants = {
            "reuse": dataclasses.replace(options.vo, reuse_map_points=True),
            "ground": load_options(str(REPO / "config" / "malaga.yaml")).vo}
        timed: dict[str, list[float]] = {}
        for name, vo_options in variants.items():
            other = VisualOdometry(CameraModel.from_config(ds.camera), vo_options)
            ms = timed[name] = []
            for img, t in zip(images, ds.frame_ns):
                s = time.perf_counter()
                other.process(img, t)
                ms.append((time.perf_counter() - s) * 1e3)
        out_reloc = _relocalization(ds, images, options)
        vio, wall = vio_run.run(ds, PipelineOptions(), progress=False)
        seq_s = (ds.frame_ns[-1] - ds.frame_ns[0]) * 1e-9
        vo_med, orb_med = statistics.median(vo_ms), statistics.median(orb_ms)
        out = {
            "vo_ms_per_frame_median": vo_med,
            "vo_ms_per_frame_mean": float(np.mean(vo_ms)),
            "vo_ms_per_frame_p95": float(np.percentile(vo_ms, 95)),
            "orb_ms_per_frame_median": orb_med,
            "vo_to_orb_ratio": vo_med / orb_med,
            "vo_tracked_fraction": vio.vo.stats.tracked_frames / max(vio.vo.stats.frames, 1),
            "pipeline_realtime_factor": seq_s / wall,
            "pipeline_frames": float(len(images)),
        }
        for name, ms in timed.items():
            out[f"vo_{name}_ms_per_frame_median"] = statistics.median(ms)
            out[f"vo_{name}_ms_per_frame_p95"] = float(np.percentile(ms, 95))
        out.update(out_reloc)
        out["orb_ms_per_frame_mean"] = float(np.mean(orb_ms))
        out["vo_to_orb_mean_ratio"] = float(np.mean(vo_ms) / np.mean(orb_ms))
        out.update(run_real())
        return out


def _relocalization(ds: EurocDataset, images: list[NDArray[np.uint8]],
                    options: PipelineOptions) -> dict[str, float]:
    """
    Time finding a lost map again: two black frames at 75 % of the drive.

    ``vo_reloc_lost_ms``: mean time of the black frames (the loss, then a search in a frame
    that shows nothing); ``vo_reloc_found_ms``: the frame that found the map (its KLT from the
    last tracked frame, PnP, and the keyframe it makes); ``vo_reloc_found``: 1 if it was found.
    """
    vo = VisualOdometry(CameraModel.from_config(ds.camera), options.vo)
    k_dark = int(0.75 * len(images))
    ms = []
    for k, (img, t) in enumerate(zip(images, ds.frame_ns)):
        frame = np.zeros_like(img) if k_dark <= k < k_dark + 2 else img
        s = time.perf_counter()
        vo.process(frame, t)
        ms.append((time.perf_counter() - s) * 1e3)
    return {"vo_reloc_lost_ms": float(np.mean(ms[k_dark:k_dark + 2])),
            "vo_reloc_found_ms": ms[k_dark + 2],
            "vo_reloc_found": float(vo.stats.relocalizations == 1
                                    and vo.stats.reinitializations == 0)}


REAL_FOLDERS = ("kitti06_snippet", "eisats_bridge", "gopro_karma", "gopro_max")


def run_real(folders: tuple[str, ...] = REAL_FOLDERS, repeats: int = 3) -> dict[str, float]:
    """
    Time the VO (defaults) against ORB(1000) detectAndCompute on real frames, ``repeats`` times.

    KITTI-layout folders (KITTI 06, EISATS) and EuRoC-layout ones (the GoPro clips, with their
    equidistant camera); the VO alone, no gyro prior. The two are timed frame by frame in turn
    (VO, then ORB on the same frame), so a machine that slows down slows both: the ratio is the
    median of the repeats' ratios of means (``_vo_to_orb_mean_ratio``); the ms figures are each
    the best repeat's mean.
    """
    limit_blas_threads()
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.io.kitti import is_kitti_folder, read_kitti_dataset
    from vio_ros.core.vo.odometry import VoState
    from vio_ros.tools.datasets import data_dir

    out: dict[str, float] = {}
    for name in folders:
        root = data_dir() / name
        if is_kitti_folder(root):
            ds = read_kitti_dataset(root)
        elif (root / "mav0" / "cam0" / "data.csv").is_file():
            ds = read_euroc_dataset(root)
        else:
            continue
        images = [ds.image(k) for k in range(len(ds.frame_ns))]
        orb = cv2.ORB.create(nfeatures=1000)
        vo_means, orb_means, ba_ms = [], [], []
        for _ in range(repeats):
            vo = VisualOdometry(CameraModel.from_config(ds.camera), PipelineOptions().vo)
            states, vo_s, orb_s = [], 0.0, 0.0
            for img, t in zip(images, ds.frame_ns):
                s = time.perf_counter()
                states.append(vo.process(img, t).state)
                m = time.perf_counter()
                orb.detectAndCompute(img, None)
                vo_s, orb_s = vo_s + (m - s), orb_s + (time.perf_counter() - m)
            vo_means.append(vo_s * 1e3 / len(images))
            orb_means.append(orb_s * 1e3 / len(images))
            ba_ms.append(vo.stats.ba_seconds * 1e3 / len(images))
        key = f"real_{name}"
        out[f"{key}_vo_ms_per_frame_mean"] = min(vo_means)
        out[f"{key}_orb_ms_per_frame_mean"] = min(orb_means)
        ratios = [v / o for v, o in zip(vo_means, orb_means)]
        out[f"{key}_vo_to_orb_mean_ratio"] = statistics.median(ratios)
        # the repeats' spread: how far the machine moves the ratio within one run
        out[f"{key}_vo_to_orb_mean_ratio_min"] = min(ratios)
        out[f"{key}_vo_to_orb_mean_ratio_max"] = max(ratios)
        # the local BA's share of the VO's time, from the fastest repeat
        best = int(np.argmin(vo_means))
        out[f"{key}_ba_ms_per_frame_mean"] = ba_ms[best]
        out[f"{key}_ba_time_fraction"] = ba_ms[best] / vo_means[best]
        out[f"{key}_tracked_fraction"] = sum(st is VoState.TRACKING for st in states) / len(states)
        out[f"{key}_maps"] = float(vo.map_id + 1)
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the figures (no arguments but --help)."""
    from bench import print_figures  # (as run_renders takes run_worlds: inside the function)

    return print_figures(run, 32, __doc__, argv)


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "vo_bench")())
