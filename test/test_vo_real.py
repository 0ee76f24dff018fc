"""
The VO on real camera images (KITTI 06 and EISATS, in VIO_DATA_DIR) and the KITTI-layout reader.

The real folders fail (not skip) under CI=true when missing. Thresholds are the issue's
acceptance figures: they were measured on these folders, the VO's options were not tuned on
them beyond the defaults the renders use.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import real_folder

from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import read_seconds_stamps, read_tum
from vio_ros.core.io.kitti import read_kitti_calib, read_kitti_dataset
from vio_ros.tools import vio_run


def _vo_run(folder: Path, out: Path) -> dict:
    assert vio_run.main(["--dataset", str(folder), "--out", str(out), "--quiet"]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_kitti06_real_frames_track_in_one_map_within_half_a_percent(
        data_dir: Path, tmp_path: Path) -> None:
    folder = real_folder(data_dir, "kitti06_snippet", "times.txt")
    m = _vo_run(folder, tmp_path)
    assert m["mode"] == "vo_only"
    assert m["vo"]["tracked_fraction"] >= 0.95
    assert m["vo"]["maps"] == 1
    assert m["vo"]["first_tracked_s"] <= 0.5  # two frames at 10 Hz, 1.2 m apart
    assert 50.0 < m["vo_path_length_m"] < 65.0
    assert m["vo_ate_sim3_pct_of_path"] <= 0.5
    # vo.tum carries the times.txt stamps of the tracked frames
    vo = read_tum(tmp_path / "vo.tum")
    stamps = set(read_seconds_stamps(folder / "times.txt"))
    assert set(vo.t_ns.tolist()) <= stamps
    assert len(vo) == m["vo"]["tracked_frames"]


def test_eisats_real_drive_tracks_in_one_map_and_holds_its_unit(
        data_dir: Path, tmp_path: Path) -> None:
    folder = real_folder(data_dir, "eisats_bridge", "speed_yawrate.csv")
    m = _vo_run(folder, tmp_path)
    assert m["vo"]["tracked_fraction"] >= 0.95
    assert m["vo"]["maps"] == 1
    u = m["vo"]["unit_vs_speed"]
    assert u["unit_windows"] >= 5
    assert u["unit_max_deviation"] <= 0.05
    assert 160.0 < m["speed_path_length_m"] < 175.0  # the README's 169.2 m


@pytest.mark.parametrize(("name", "black"), [("kitti06_snippet", 1), ("eisats_bridge", 3)])
def test_real_drive_through_black_frames_keeps_its_one_map(data_dir: Path, tmp_path: Path,
                                                           name: str, black: int) -> None:
    """
    Black frames mid-drive in the real folders: the VO finds its map again (one map, one unit).

    Measured (keyframes at half the mapped tracks, or below 50): KITTI 06 (10 Hz, 1.15 m a
    frame) with frame 25 black: 1 map, ATE 0.079 % of the path (0.094 % without the black
    frame); EISATS (21 Hz) with frames 25-27 black: 1 map, its unit within 2.1 % of its mean.
    Without relocalisation each starts a second map; on EISATS so does a found map's keyframe
    that checks descriptors (57 tracks found, 24 kept) or a keyframe rule without the 50.
    """
    src = real_folder(data_dir, name, "times.txt")
    folder = tmp_path / name  # a copy in the test's tmp: the shared data stay untouched
    shutil.copytree(src, folder)
    frames = sorted((folder / "image_0").glob("*.png"))
    for f in frames[25:25 + black]:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(f), np.zeros_like(img))
    m = _vo_run(folder, tmp_path / "run")
    v = m["vo"]
    assert v["maps"] == 1 and v["relocalizations"] == 1 and v["reinitializations"] == 0
    assert v["tracked_fraction"] >= 0.95
    if name == "kitti06_snippet":  # ground truth: the ATE
        assert m["vo_ate_sim3_pct_of_path"] <= 0.5
    else:  # the speed channel: the VO's unit over the drive
        assert v["unit_vs_speed"]["unit_max_deviation"] <= 0.05


def test_euroc_real_standstill_frames_do_not_invent_motion(data_dir: Path) -> None:
    """95 real frames of a MAV on the floor: the VO must not initialise a map from noise."""
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.vo.camera import CameraModel
    from vio_ros.core.vo.odometry import VisualOdometry, VoState

    ds = read_euroc_dataset(real_folder(data_dir, "euroc_v101", "cam0/data.csv"))
    vo = VisualOdometry(CameraModel.from_config(ds.camera))
    poses = [r.T_VC for r in (vo.process(img, t) for img, t in zip(ds.images(), ds.frame_ns))
             if r.state is VoState.TRACKING and r.T_VC is not None]
    if poses:  # a map, if any, must stay where it started (within 5 % of one VO unit)
        assert max(float(np.linalg.norm(T[:3, 3] - poses[0][:3, 3])) for T in poses) < 0.05


# ---------------------------------------------------------------------- the reader
def _kitti_folder(root: Path, calib: str, n: int = 3, times: str | None = None) -> Path:
    (root / "image_0").mkdir(parents=True)
    for k in range(n):
        cv2.imwrite(str(root / "image_0" / f"{k:06d}.png"), np.full((40, 60), 100, np.uint8))
    (root / "calib.txt").write_text(calib)
    (root / "times.txt").write_text(times if times is not None
                                    else "".join(f"{0.1 * k:.6e}\n" for k in range(n)))
    return root


P0 = "700.0 0.0 30.0 0.0 0.0 700.0 20.0 0.0 0.0 0.0 1.0 0.0"


@pytest.mark.parametrize("calib", [f"P0: {P0}\nP1: {P0}\n", f"{P0}\n{P0}\n"],
                         ids=["prefixed", "bare"])
def test_kitti_reader_takes_calib_with_or_without_prefixes(tmp_path: Path, calib: str) -> None:
    ds = read_kitti_dataset(_kitti_folder(tmp_path, calib))
    assert ds.camera.intrinsics.tolist() == [700.0, 700.0, 30.0, 20.0]
    assert ds.camera.resolution == (60, 40)
    assert ds.frame_ns == [0, 100_000_000, 200_000_000]
    assert not ds.has_imu and ds.gt is None and ds.speed is None


def test_kitti_reader_errors_name_file_and_line(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"calib.txt:2: expected 12 values"):
        read_kitti_calib(_kitti_folder(tmp_path / "a", "# comment\nP0: 1 2 3\n") / "calib.txt")
    with pytest.raises(DataError, match=r"times.txt: 2 stamps for 3 images"):
        read_kitti_dataset(_kitti_folder(tmp_path / "b", P0, times="0.0\n0.1\n"))
    with pytest.raises(DataError, match=r"times.txt:2: .*does not increase"):
        read_kitti_dataset(_kitti_folder(tmp_path / "c", P0, times="0.0\n0.0\n0.2\n"))
    with pytest.raises(DataError, match=r"calib.txt.*not an intrinsic matrix"):
        read_kitti_calib(_kitti_folder(tmp_path / "d", "P0: " + "1 " * 12) / "calib.txt")


def test_vio_run_on_a_broken_kitti_folder_exits_2_naming_the_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = _kitti_folder(tmp_path / "k", P0, times="0.0\nzero\n0.2\n")
    assert vio_run.main(["--dataset", str(root), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "times.txt:2" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_vio_run_passes_over_a_kitti_frame_it_cannot_read(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A frame file cut short (or missing) is named, counted and passed over: the VO goes on."""
    root = _kitti_folder(tmp_path / "k", P0, n=5)
    (root / "image_0" / "000002.png").write_bytes(b"\x89PNG\r\n")
    out = tmp_path / "o"
    assert vio_run.main(["--dataset", str(root), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "1 of 5 frames could not be read" in err and "000002.png" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["unreadable_frames"] == 1 and m["unreadable_frame_files"][0].endswith("000002.png")
    assert m["vo"]["frames"] == 4


def test_speed_reference_integrates_the_trapezoid(tmp_path: Path) -> None:
    root = _kitti_folder(tmp_path, P0, n=3)
    (root / "speed_yawrate.csv").write_text("t_s,speed_mps,yaw_rate_radps\n0.0,10.0,0\n"
                                            "0.1,12.0,0\n0.2,12.0,0\n")
    sp = read_kitti_dataset(root).speed
    assert sp is not None
    assert sp.distance(0, 200_000_000) == pytest.approx(1.1 + 1.2)
    assert sp.distance(50_000_000, 100_000_000) == pytest.approx(0.05 * 11.5)


@pytest.mark.parametrize("relocalize_s", [1.0, 0.0], ids=["relocalised", "new_map"])
def test_vo_tracks_again_within_a_second_of_a_blackout(rendered_drive: Path,
                                                       relocalize_s: float) -> None:
    """
    Two black frames mid-drive lose the map; tracking is back well within 1 s.

    By default the lost map is found again (same map id, no new initialisation); without
    relocalisation a new map starts.
    """
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.options import VoOptions
    from vio_ros.core.vo.camera import CameraModel
    from vio_ros.core.vo.odometry import VisualOdometry, VoState

    ds = read_euroc_dataset(rendered_drive)
    vo = VisualOdometry(CameraModel.from_config(ds.camera),
                        VoOptions(relocalize_max_s=relocalize_s))
    k_dark = int(0.75 * len(ds.frame_ns))  # 9 s: the car drives
    states = []
    for k, (t, img) in enumerate(zip(ds.frame_ns, ds.images())):
        if k_dark <= k < k_dark + 2:
            img = np.zeros_like(img)
        r = vo.process(img, t)
        states.append((t, r.state, r.map_id))
    lost = [t for t, s, _ in states if s is VoState.LOST]
    assert lost, "the blackout must lose the map"
    back = [(t, m) for t, s, m in states if s is VoState.TRACKING and t > lost[0]]
    assert back and (back[0][0] - lost[0]) * 1e-9 <= 1.0
    if relocalize_s > 0:
        assert back[0][0] == ds.frame_ns[k_dark + 2]  # the first frame after the blackout
        assert {m for _, m in back} == {0}
        assert vo.stats.relocalizations == 1 and vo.stats.reinitializations == 0
    else:
        assert {m for _, m in back} == {1}
        assert vo.stats.relocalizations == 0 and vo.stats.reinitializations == 1


@pytest.mark.parametrize("name", ["gopro_karma", "gopro_max"])
def test_gopro_real_clips_track_in_one_map_with_their_fisheye_model(data_dir: Path,
                                                                    name: str) -> None:
    """The GoPro clips' own (approximate) equidistant camera; the VO alone, no gyro prior."""
    from vio_ros.core.io.euroc import read_euroc_dataset
    from vio_ros.core.vo.camera import CameraModel
    from vio_ros.core.vo.odometry import VisualOdometry, VoState

    ds = read_euroc_dataset(real_folder(data_dir, name, "mav0/cam0/data.csv"))
    assert ds.camera.distortion_model == "equidistant"
    vo = VisualOdometry(CameraModel.from_config(ds.camera))
    states = [vo.process(img, t).state for t, img in zip(ds.frame_ns, ds.images())]
    first = next(k for k, s in enumerate(states) if s is VoState.TRACKING)
    assert (ds.frame_ns[first] - ds.frame_ns[0]) * 1e-9 <= 1.5
    after = states[first:]
    assert sum(s is VoState.TRACKING for s in after) / len(after) >= 0.95
    assert vo.map_id == 0  # one map
