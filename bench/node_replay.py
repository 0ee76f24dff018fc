"""
vio_node fed by vio_replay from a separate process: the node and soak benchmarks' common part.

:func:`write_bag` writes IMU and mono8 images to a rosbag2 (``/imu``, ``/image``: the node's
default topic names). :func:`replay_into_node` runs a :class:`VioNode` in this process with a
SingleThreadedExecutor, starts ``vio_replay`` on the bag in a child process, and measures while
it plays: the node's RSS, the messages it received against those in the bag, the frames its VO
queue dropped, the latency of every VO update (image arrival to the first odometry message that
includes it, the node's own histogram), the longest gap between odometry stamps, and the CPU
time of both processes.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from vio_ros.core.io.formats import ImuData
from vio_ros.core.options import ImuNoise
from vio_ros.core.threads import limit_blas_threads
from vio_ros.ros.conversions import stamp_to_ns
from vio_ros.ros.vio_node import VioNode

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def rss_mb(pid: int | None = None) -> float:
    """
    Return a process's resident set size [MB].

    This process's by default; from /proc, else this process's peak; 0 for a process that has
    ended.
    """
    try:
        status = Path(f"/proc/{pid if pid is not None else 'self'}/status").read_text()
        for line in status.splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        if pid is not None:
            return 0.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _header(t_ns: int, frame: str) -> Any:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                    frame_id=frame)


def write_bag(path: Path, imu: ImuData, noise: ImuNoise,
              frames: Iterable[tuple[int, np.ndarray]]) -> dict[str, int]:
    """
    Write ``imu`` and the (stamp [ns], mono8 image) ``frames`` to the rosbag2 ``path`` (mcap).

    Messages are written in stamp order; returns the count per topic.
    """
    v3 = T["geometry_msgs/msg/Vector3"]
    q0 = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    cov_w = np.eye(3).reshape(-1) * noise.gyro_noise_density**2 * noise.rate_hz
    cov_a = np.eye(3).reshape(-1) * noise.accel_noise_density**2 * noise.rate_hz
    no_cov = np.zeros(9)
    no_cov[0] = -1.0  # REP-145: no orientation
    counts = {"/imu": 0, "/image": 0}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=TS)
        c_img = w.add_connection("/image", "sensor_msgs/msg/Image", typestore=TS)
        it = iter(frames)
        nxt = next(it, None)
        for i, t in enumerate(imu.t_ns.tolist()):
            while nxt is not None and nxt[0] <= t:
                ft, img = nxt
                msg = T["sensor_msgs/msg/Image"](
                    header=_header(ft, "camera"), height=img.shape[0], width=img.shape[1],
                    encoding="mono8", is_bigendian=0, step=img.shape[1],
                    data=np.ascontiguousarray(img, dtype=np.uint8).reshape(-1))
                w.write(c_img, int(ft), TS.serialize_cdr(msg, msg.__msgtype__))
                counts["/image"] += 1
                nxt = next(it, None)
            wv, av = imu.w[i], imu.a[i]
            msg = T["sensor_msgs/msg/Imu"](
                header=_header(t, "imu"), orientation=q0, orientation_covariance=no_cov,
                angular_velocity=v3(x=float(wv[0]), y=float(wv[1]), z=float(wv[2])),
                angular_velocity_covariance=cov_w,
                linear_acceleration=v3(x=float(av[0]), y=float(av[1]), z=float(av[2])),
                linear_acceleration_covariance=cov_a)
            w.write(c_imu, int(t), TS.serialize_cdr(msg, msg.__msgtype__))
            counts["/imu"] += 1
    return counts


def replay_into_node(bag: Path, params: list[Parameter], rate: float, *,
                     sample_every_s: float = 5.0,
                     on_sample: Callable[[dict[str, float]], None] | None = None,
                     marks_ns: Iterable[int] = ()) -> dict[str, Any]:
    """
    Play ``bag`` with vio_replay (child process, ``--rate rate``) into an in-process vio_node.

    ``params``: the node's parameter overrides. Every ``sample_every_s`` [s] of wall time a
    sample (wall [s], RSS [MB] of the node and its VO process together and of the VO process
    alone, IMU and images received, odometry count) is taken and passed to
    ``on_sample``. ``marks_ns``: stamps [ns] at which to keep the odometry position (the first
    message at or after each). Returns the measurements (see the module docstring) with the
    samples and the marked positions. BLAS runs on one thread, as in ``vio_node``'s main.
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    limit_blas_threads()
    ctx = Context()
    rclpy.init(context=ctx)
    node = VioNode(context=ctx, parameter_overrides=params)
    helper = Node("node_replay_monitor", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(helper)
    odom: dict[str, Any] = {"last_ns": None, "max_gap_ns": 0, "last": None}
    marks = sorted(int(t) for t in marks_ns)
    marked: list[tuple[int, list[float]]] = []

    def on_odom(msg: Odometry) -> None:
        t = stamp_to_ns(msg.header.stamp)
        if odom["last_ns"] is not None:
            odom["max_gap_ns"] = max(odom["max_gap_ns"], t - odom["last_ns"])
        odom["last_ns"], odom["last"] = t, msg
        while marks and t >= marks[0]:
            p = msg.pose.pose.position
            marked.append((marks.pop(0), [p.x, p.y, p.z]))

    helper.create_subscription(Odometry, "odometry", on_odom, 200)
    cmd = [sys.executable, "-m", "vio_ros.ros.replay", str(bag), "--rate", str(rate),
           "--wait-for-subscribers"]
    samples: list[dict[str, float]] = []
    c = node.counters
    cpu0, wall0 = time.process_time(), time.monotonic()
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # children waited for before this run
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=os.environ.copy())
    next_sample = wall0
    try:
        while child.poll() is None:
            ex.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if now >= next_sample:
                proc = node.vo_process
                vo_rss = rss_mb(proc.pid) if proc is not None else 0.0
                # the node's memory: its process and its VO's
                s = {"wall_s": now - wall0, "rss_mb": rss_mb() + vo_rss, "vo_rss_mb": vo_rss,
                     "imu": float(c.imu),
                     "images": float(c.images), "odometry": float(c.odometry)}
                samples.append(s)
                if on_sample is not None:
                    on_sample(s)
                next_sample = now + sample_every_s
        end = time.monotonic() + 2.0
        while time.monotonic() < end:  # the last messages and VO results
            ex.spin_once(timeout_sec=0.02)
        out, err = child.communicate()
        wall = time.monotonic() - wall0
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        worker = node.worker
        vo_cpu = node.vo_process.cpu_s if node.vo_process is not None else 0.0
        st = node.pipeline.stats
        last = odom["last"]
        res: dict[str, Any] = {
            "replay_exit": child.returncode,
            "replay_output": (out.strip() + " " + err.strip()[-300:]).strip(),
            "wall_s": wall,
            "imu_received": c.imu,
            "images_received": c.images,
            "bad_messages": c.bad_imu + c.bad_images,
            "imu_gaps": c.imu_gaps,
            "frames_dropped_by_vo_queue": worker.dropped if worker is not None else None,
            "vo_errors": worker.errors if worker is not None else None,
            "vo_keyframes": worker.stats.keyframes if worker is not None else None,
            "vo_updates": st.updates,
            "vo_rejected_updates": st.rejected_updates,
            "reanchors": st.reanchors,
            "odometry_messages": c.odometry,
            "odometry_max_gap_s": odom["max_gap_ns"] * 1e-9,
            "latency_ms_p50": node.latency.percentile(50),
            "latency_ms_p95": node.latency.percentile(95),
            "latency_ms_p99": node.latency.percentile(99),
            "latency_ms_max": node.latency.max_ms,
            "latency_samples": node.latency.count,
            # the node's process and its VO process (vo_process), together and the VO's alone
            "node_process_cpu_percent": (time.process_time() - cpu0 + vo_cpu) / wall * 100.0,
            "vo_process_cpu_percent": vo_cpu / wall * 100.0,
            "replay_process_cpu_percent": (kids.ru_utime + kids.ru_stime - kids0.ru_utime
                                           - kids0.ru_stime) / wall * 100.0,
            "phase": node.pipeline.phase.value,
            "lambda": node.pipeline.filter.scale if node.pipeline.filter.t_ns else None,
            "final_position": None if last is None else [
                last.pose.pose.position.x, last.pose.pose.position.y, last.pose.pose.position.z],
            "samples": samples,
            "marked_positions": marked,
        }
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        ex.shutdown()
        node.destroy_node()
        helper.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return res
