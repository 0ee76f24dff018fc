"""vio_bag_demo end to end: Málaga-layout extract -> malaga_to_bag -> vio_replay -> vio_node."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.parametrize("compressed", [False, True])
def test_bag_demo_runs_the_ros_path_and_reports(tmp_path: Path, compressed: bool) -> None:
    """The raw path, and the JPEG frames as sensor_msgs/CompressedImage (image_transport)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str(tmp_path / "ros_log"))
    r = subprocess.run([sys.executable, "-m", "vio_ros.tools.bag_demo", "--duration", "14",
                        "--out", str(tmp_path / "demo")] + (["--compressed"] if compressed else []),
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "true lambda" in r.stdout and "ATE" in r.stdout
    m = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert m["odometry_messages"] > 500 and m["vo_poses"] > 100
    # the VO keeps up: a few frames may be dropped (the bounded queue drops the oldest by
    # design), never a systematic share. 0-1 of 278 on a quiet 2-core machine; 14 (5 %) with a
    # second test suite running beside it (the VO process runs at nice +5, so under load it
    # yields to the node's IMU callbacks); with the VO on a thread of the node the node bench
    # drops 3-22 % at 1x. `make bench` measures the drop rate; this bound only catches a VO
    # that does not keep up at all.
    d = m["diagnostics"]
    assert int(d["dropped_frames"]) <= 0.06 * int(d["images"]), d
    # config/malaga.yaml: the node's VO holds its unit with the road at most keyframes
    assert int(d["vo_ground_fits"]) > 0.5 * int(d["vo_keyframes"]) > 0, d
    # every tracking failure ends in a map found again or a new one (or the end of the bag)
    assert int(d["vo_relocalizations"]) + int(d["vo_reinitializations"]) <= int(d["vo_lost"]), d
    # lambda and ATE (two runs here: final error 0.8 % and 3.0 %, within 5 % after 4.5-5.8 s,
    # ATE 1.2-1.6 % of the 63 m path; the bounds leave room for a loaded CI machine)
    assert m["final_scale_error"] is not None and m["final_scale_error"] < 0.06
    assert m["t_within_5pct"] is not None and m["t_within_5pct"] < 10.0
    assert m["ate_se3_m"] < 0.04 * m["path_length_m"]
    for name in ("scale.png", "topview.png"):
        assert (tmp_path / "demo" / name).stat().st_size > 0
    meta = (tmp_path / "demo" / "demo_bag" / "metadata.yaml").read_text()
    assert ("sensor_msgs/msg/CompressedImage" in meta) == compressed
    assert int(d["bad_images"]) == 0, d
