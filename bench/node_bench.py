"""
Node benchmark: vio_node with its internal VO fed in real time.

A rendered 20 s drive (800x600 images at 20 Hz, IMU at 200 Hz) is published from a helper node in
the same process, at the recording's own pace. Reports:

- ``node_imu_drop_count``: IMU messages sent minus received by the node;
- ``node_latency_ms_p50``/``_p95``: wall time from publishing an image (once the filter runs) to
  the odometry message published right after the node fused that image's VO pose;
- ``node_dropped_frames``: frames the VO thread's queue dropped;
- ``node_cpu_percent``: process CPU time over wall time (node, VO thread and publisher together;
  200 % = both cores).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, Imu

from vio_ros.core.io.euroc import read_euroc_dataset
from vio_ros.core.pipeline import Phase
from vio_ros.ros.conversions import ns_to_stamp
from vio_ros.ros.vio_node import VioNode
from vio_ros.tools import vio_simulate


def run(duration_s: float = 20.0) -> dict[str, Any]:
    """Play a rendered drive in real time through the node; return the measurements."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    with tempfile.TemporaryDirectory() as d:
        vio_simulate.main(["--duration", str(duration_s), "--imu-rate", "200", "--seed", "3",
                           "--out", d])
        ds = read_euroc_dataset(Path(d))
        images = [ds.image(k) for k in range(len(ds.frame_ns))]
    cam = ds.camera
    ctx = Context()
    rclpy.init(context=ctx)
    node = VioNode(context=ctx, parameter_overrides=[
        Parameter("camera.T_BS", value=[float(v) for v in cam.T_BS.reshape(-1)]),
        Parameter("camera.intrinsics", value=[float(v) for v in cam.intrinsics]),
        Parameter("camera.resolution", value=list(cam.resolution)),
        Parameter("imu.rate_hz", value=200.0)])
    helper = Node("node_bench_helper", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(helper)
    pub_imu = helper.create_publisher(Imu, "imu", 400)
    pub_img = helper.create_publisher(Image, "image", qos_profile_sensor_data)
    while pub_imu.get_subscription_count() == 0 or pub_img.get_subscription_count() == 0:
        ex.spin_once(timeout_sec=0.01)
    imu = ds.imu
    events = sorted([(int(t), 0, i) for i, t in enumerate(imu.t_ns)]
                    + [(int(t), 1, k) for k, t in enumerate(ds.frame_ns)])
    t0 = events[0][0]
    published: dict[int, float] = {}  # image stamp -> time.monotonic() of its publish
    sent = 0
    cpu0, wall0 = time.process_time(), time.monotonic()
    for t, kind, i in events:
        due = wall0 + (t - t0) * 1e-9
        while time.monotonic() < due:
            ex.spin_once(timeout_sec=max(0.0, due - time.monotonic()))
        if kind == 0:
            msg = Imu()
            msg.header.stamp = ns_to_stamp(t)
            w, a = imu.w[i], imu.a[i]
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = map(float, w)
            (msg.linear_acceleration.x, msg.linear_acceleration.y,
             msg.linear_acceleration.z) = map(float, a)
            pub_imu.publish(msg)
            sent += 1
        else:
            img = Image()
            img.header.stamp = ns_to_stamp(t)
            img.height, img.width = images[i].shape
            img.encoding, img.step = "mono8", images[i].shape[1]
            img.data = images[i].tobytes()
            if node.pipeline.phase is Phase.RUNNING:
                published[t] = time.monotonic()
            pub_img.publish(img)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)
    wall = time.monotonic() - wall0
    cpu = (time.process_time() - cpu0) / wall * 100.0
    lat = [(done - published[t]) * 1e3 for t, done in node.fused_images if t in published]
    worker = node.worker
    out = {
        "node_imu_sent": sent,
        "node_imu_drop_count": sent - node.counters.imu,
        "node_images_sent": len(images),
        "node_dropped_frames": worker.dropped if worker is not None else None,
        "node_latency_ms_p50": float(np.percentile(lat, 50)) if lat else None,
        "node_latency_ms_p95": float(np.percentile(lat, 95)) if lat else None,
        "node_latency_samples": len(lat),
        "node_cpu_percent": cpu,
        "node_vo_updates": node.pipeline.stats.updates,
    }
    ex.shutdown()
    node.destroy_node()
    helper.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return out


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k:32s} {v}")
