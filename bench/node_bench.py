"""
Node benchmark: vio_node fed in real time (IMU 200 Hz, VO poses 10 Hz, 20 s of a simulated drive).

Reports node_imu_drop_count (IMU messages sent minus received by the node),
node_latency_ms_p50/_p95 (wall time from publishing a VO pose, once the filter runs, to the
first odometry published after the node applied it; external VO: the image -> odometry latency
needs the in-process VO), node_cpu_percent (process CPU time over wall time, node and publisher
together).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from vio_ros.core.pipeline import Phase
from vio_ros.ros.conversions import ns_to_stamp
from vio_ros.ros.vio_node import VioNode
from vio_ros.tools.vio_demo import simulated_inputs


def run(duration_s: float = 20.0) -> dict[str, Any]:
    """Play the drive in real time through the node; return the measurements."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    inputs = simulated_inputs(duration_s, 2.5, 0)
    ctx = Context()
    rclpy.init(context=ctx)
    T = inputs.camera.T_BS
    node = VioNode(context=ctx, parameter_overrides=[
        Parameter("camera.T_BS", value=[float(v) for v in T.reshape(-1)])])
    helper = Node("node_bench_helper", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(helper)
    pub_imu = helper.create_publisher(Imu, "imu", 400)
    pub_vo = helper.create_publisher(PoseWithCovarianceStamped, "vo_pose", 10)
    pending: list[tuple[float, int]] = []  # (wall time of the VO publish, update count before)
    latencies: list[float] = []

    def on_odom(_: Odometry) -> None:
        n = node.pipeline.stats.updates + node.pipeline.stats.rejected_updates
        while pending and n > pending[0][1]:
            latencies.append((time.perf_counter() - pending.pop(0)[0]) * 1e3)

    helper.create_subscription(Odometry, "odometry", on_odom, 100)
    while pub_imu.get_subscription_count() == 0:
        ex.spin_once(timeout_sec=0.01)
    imu, vo = inputs.imu, inputs.vo
    t0_bag = int(imu.t_ns[0])
    j = 0
    sent = 0
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for i in range(len(imu.t_ns)):
        t = int(imu.t_ns[i])
        due = wall0 + (t - t0_bag) * 1e-9
        while time.perf_counter() < due:
            ex.spin_once(timeout_sec=max(0.0, due - time.perf_counter()))
        msg = Imu()
        msg.header.stamp = ns_to_stamp(t)
        w, a = imu.w[i], imu.a[i]
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = map(float, w)
        (msg.linear_acceleration.x, msg.linear_acceleration.y,
         msg.linear_acceleration.z) = map(float, a)
        pub_imu.publish(msg)
        sent += 1
        # the VO result of a frame arrives ~30 ms after its stamp (a VO thread's delay)
        while j < len(vo) and int(vo.t_ns[j]) + 30_000_000 <= t:
            m = PoseWithCovarianceStamped()
            m.header.stamp = ns_to_stamp(int(vo.t_ns[j]))
            p, q = vo.p[j], vo.q[j]
            pos, o = m.pose.pose.position, m.pose.pose.orientation
            pos.x, pos.y, pos.z = map(float, p)
            o.w, o.x, o.y, o.z = map(float, q)
            if node.pipeline.phase is Phase.RUNNING:  # before that, poses wait for the init
                pending.append((time.perf_counter(), node.pipeline.stats.updates
                                + node.pipeline.stats.rejected_updates))
            pub_vo.publish(m)
            j += 1
    end = time.perf_counter() + 1.0
    while time.perf_counter() < end:
        ex.spin_once(timeout_sec=0.01)
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0) * 100.0
    out = {
        "node_imu_sent": sent,
        "node_imu_drop_count": sent - node.counters.imu,
        "node_latency_ms_p50": float(np.percentile(latencies, 50)) if latencies else None,
        "node_latency_ms_p95": float(np.percentile(latencies, 95)) if latencies else None,
        "node_latency_samples": len(latencies),
        "node_cpu_percent": cpu,
        "node_final_scale_error": abs(node.pipeline.filter.scale / 2.5 - 1.0),
    }
    ex.shutdown()
    node.destroy_node()
    helper.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return out


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k:32s} {v}")
