"""
Node benchmark: vio_node with its internal VO, fed in real time by vio_replay in another process.

A rendered 20 s drive (800x600 images at 20 Hz, IMU at 200 Hz) is written to a bag and played
at its own pace by ``vio_replay`` (a child process, so a busy node cannot slow its own input).
Reports (``node_*`` keys of ``build/bench.json``):

- ``node_imu_drop_count``: IMU messages in the bag minus those the node received;
- ``node_latency_ms_p50``/``_p95``/``_p99``: over every VO update, from the image's arrival to
  the first odometry message that includes its update (on arrival or delayed until the IMU
  reaches its stamp);
- ``node_dropped_frames``: frames the VO thread's queue dropped;
- ``node_cpu_percent`` / ``node_replay_cpu_percent``: CPU time over wall time of the node's
  process (node and VO thread; 200 % = both cores) and of the replay process.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from rclpy.parameter import Parameter

from vio_ros.core.io.euroc import read_euroc_dataset
from vio_ros.tools import vio_simulate


def run(duration_s: float = 20.0) -> dict[str, Any]:
    """Play a rendered drive in real time through the node; return the measurements."""
    from bench.node_replay import replay_into_node, write_bag

    with tempfile.TemporaryDirectory() as d:
        vio_simulate.main(["--duration", str(duration_s), "--imu-rate", "200", "--seed", "3",
                           "--out", d])
        ds = read_euroc_dataset(Path(d))
        frames = ((int(t), ds.image(k)) for k, t in enumerate(ds.frame_ns))
        bag = Path(d) / "bag"
        counts = write_bag(bag, ds.imu, ds.noise, frames)
        cam = ds.camera
        params = [Parameter("camera.T_BS", value=[float(v) for v in cam.T_BS.reshape(-1)]),
                  Parameter("camera.intrinsics", value=[float(v) for v in cam.intrinsics]),
                  Parameter("camera.resolution", value=list(cam.resolution)),
                  Parameter("imu.rate_hz", value=200.0)]
        res = replay_into_node(bag, params, 1.0)
    return {
        "node_imu_sent": counts["/imu"],
        "node_imu_drop_count": counts["/imu"] - res["imu_received"],
        "node_images_sent": counts["/image"],
        "node_images_received": res["images_received"],
        "node_dropped_frames": res["frames_dropped_by_vo_queue"],
        "node_latency_ms_p50": res["latency_ms_p50"],
        "node_latency_ms_p95": res["latency_ms_p95"],
        "node_latency_ms_p99": res["latency_ms_p99"],
        "node_latency_ms_max": res["latency_ms_max"],
        "node_latency_samples": res["latency_samples"],
        "node_cpu_percent": res["node_process_cpu_percent"],
        "node_replay_cpu_percent": res["replay_process_cpu_percent"],
        "node_vo_updates": res["vo_updates"],
        "node_odometry_max_gap_s": res["odometry_max_gap_s"],
        "node_replay_exit": res["replay_exit"],
    }


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k:32s} {v}")
