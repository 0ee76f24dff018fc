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
- ``node_cpu_percent`` / ``node_replay_cpu_percent``: CPU time over wall time of the node (its
  process and its VO process; 200 % = both cores) and of the replay process.

The node runs as shipped (the VO in a process of its own, ``vo_process: true``); the same bag is
then played into a node with ``vo_process: false`` (the VO on a thread of the node), and those
figures come under ``node_thread_*`` keys.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from rclpy.parameter import Parameter

from vio_ros.core.io.euroc import read_euroc_dataset
from vio_ros.tools import vio_simulate


def run(duration_s: float = 20.0, thread_too: bool = True, rate: float = 1.0) -> dict[str, Any]:
    """
    Play a rendered drive through the node; return the measurements.

    The drive is played at ``rate`` times real time, and with ``thread_too`` also through a
    node with the VO on a thread.
    """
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
        res = replay_into_node(bag, params, rate)
        out = _keys("node", counts, res)
        if thread_too:
            thread = replay_into_node(bag, [*params, Parameter("vo_process", value=False)], rate)
            out.update(_keys("node_thread", counts, thread))
    return out


def _keys(prefix: str, counts: dict[str, int], res: dict[str, Any]) -> dict[str, Any]:
    """Return the bench's keys (``prefix`` + ``_imu_sent`` ...) of one replay's result."""
    out = {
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
        "node_vo_process_cpu_percent": res["vo_process_cpu_percent"],
        "node_replay_cpu_percent": res["replay_process_cpu_percent"],
        "node_vo_updates": res["vo_updates"],
        "node_odometry_max_gap_s": res["odometry_max_gap_s"],
        "node_replay_exit": res["replay_exit"],
    }
    return {prefix + k[len("node"):]: v for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    """Run the node bench and print its figures."""
    import argparse

    ap = argparse.ArgumentParser(description="the node fed in real time (or faster) by a bag")
    ap.add_argument("--rate", type=float, default=1.0, help="replay speed factor")
    ap.add_argument("--process-only", action="store_true", help="no vo_process false run")
    a = ap.parse_args(argv)
    for k, v in run(thread_too=not a.process_only, rate=a.rate).items():
        print(f"{k:36s} {v}")
    return 0


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "node_bench")())
