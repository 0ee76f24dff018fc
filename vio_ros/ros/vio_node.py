"""
The ROS 2 node: IMU + VO poses in, metric odometry and a scale diagnostic out.

This node fuses an external VO (``vo_pose``, geometry_msgs/PoseWithCovarianceStamped, the camera
pose in the VO's own frame and unit) with the IMU through the core :class:`FusionPipeline`. The
callbacks only convert messages and hand them on; bad messages are counted, never fatal.
Topics (all remappable):

- in: ``imu`` (sensor_msgs/Imu), ``vo_pose`` (geometry_msgs/PoseWithCovarianceStamped)
- out: ``odometry`` (nav_msgs/Odometry), ``/diagnostics`` (diagnostic_msgs/DiagnosticArray),
  ``~/scale`` (geometry_msgs/Vector3Stamped: x = lambda, y = sigma_lambda [VO units / m],
  z = 1 when converged), optional ``~/path`` (nav_msgs/Path)
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, Vector3Stamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu

from vio_ros.core.geometry import quat_normalize, rot_to_quat
from vio_ros.core.options import ImuNoise, OptionsError, apply_overrides
from vio_ros.core.pipeline import FusionPipeline, Phase
from vio_ros.ros.conversions import (
    MessageError,
    imu_from_msg,
    ns_to_stamp,
    odometry_msg,
    pose_from_msg,
)
from vio_ros.ros.parameters import declare_options, option_descriptions, read_options

# best effort subscribers accept both reliable and best-effort publishers
IMU_QOS = QoSProfile(depth=400, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.BEST_EFFORT)
VO_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.BEST_EFFORT)


@dataclasses.dataclass
class NodeCounters:
    """What the diagnostics report."""

    imu: int = 0
    vo: int = 0
    bad_imu: int = 0
    bad_vo: int = 0
    imu_gaps: int = 0
    odometry: int = 0
    last_error: str = ""


class VioNode(Node):
    """IMU + external VO fusion node (see the module docstring for topics)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("vio_node", **kwargs)
        declare_options(self)
        desc = option_descriptions()
        for f in dataclasses.fields(ImuNoise):
            default = getattr(ImuNoise(), f.name)
            self.declare_parameter(f"imu.{f.name}", default, ParameterDescriptor(
                description=desc.get(f.name, ""), dynamic_typing=True))
        self.declare_parameter("vo_source", "external", ParameterDescriptor(
            description="'external': VO poses on vo_pose (the in-process VO comes later)"))
        self.declare_parameter("camera.T_BS", [float(v) for v in np.eye(4).reshape(-1)],
                               ParameterDescriptor(description="camera pose in the body, "
                                                               "4x4 row-major (16 numbers)"))
        self.declare_parameter("frame_id", "odom")
        self.declare_parameter("child_frame_id", "base_link")
        self.declare_parameter("publish_path", False)
        self.declare_parameter("diagnostics_period_s", 1.0)
        options = read_options(self)
        noise = self._read_noise()
        if self.get_parameter("vo_source").value != "external":
            raise OptionsError(f"parameter vo_source = {self.get_parameter('vo_source').value!r}:"
                               " only 'external' is available")
        T = np.asarray(self.get_parameter("camera.T_BS").value, dtype=np.float64)
        if T.shape != (16,) or not np.all(np.isfinite(T)):
            raise OptionsError("parameter camera.T_BS: needs 16 finite numbers (4x4 row-major)")
        T = T.reshape(4, 4)
        R = T[:3, :3]
        if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-3 or np.linalg.det(R) < 0.0:
            raise OptionsError("parameter camera.T_BS: the rotation block is not a rotation")
        period = float(self.get_parameter("diagnostics_period_s").value)
        if not period > 0.0:
            raise OptionsError(f"parameter diagnostics_period_s = {period}: must be > 0")
        self.noise = noise
        self.pipeline = FusionPipeline(options, noise, q_IC=rot_to_quat(R), p_IC=T[:3, 3])
        self.frame_id = str(self.get_parameter("frame_id").value)
        self.child_frame_id = str(self.get_parameter("child_frame_id").value)
        self.counters = NodeCounters()
        self._last_imu_ns: int | None = None
        self._imu_period_ns = int(1e9 / noise.rate_hz)
        self._imu_rate_window: list[int] = []
        self._n_updates = 0
        self.pub_odom = self.create_publisher(Odometry, "odometry", 50)
        self.pub_scale = self.create_publisher(Vector3Stamped, "~/scale", 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.pub_path = (self.create_publisher(Path, "~/path", 1)
                         if self.get_parameter("publish_path").value else None)
        self._path = Path()
        self.create_subscription(Imu, "imu", self._on_imu, IMU_QOS)
        self.create_subscription(PoseWithCovarianceStamped, "vo_pose", self._on_vo, VO_QOS)
        self.create_timer(period, self.publish_diagnostics)

    def _read_noise(self) -> ImuNoise:
        noise = ImuNoise()
        values = {f.name: self.get_parameter(f"imu.{f.name}").value
                  for f in dataclasses.fields(ImuNoise)}
        try:
            apply_overrides(noise, values, "parameter imu")
            noise.validate()
        except OptionsError as exc:
            raise OptionsError(str(exc).replace("imu.", "parameter imu.", 1)
                               if "parameter" not in str(exc) else str(exc)) from None
        return noise

    # ------------------------------------------------------------------ callbacks
    def _on_imu(self, msg: Imu) -> None:
        try:
            sample = imu_from_msg(msg, "imu")
        except MessageError as exc:
            self._bad("imu", str(exc))
            return
        if self._last_imu_ns is not None and \
                sample.t_ns - self._last_imu_ns > 5 * self._imu_period_ns:
            self.counters.imu_gaps += 1
        if not self.pipeline.add_imu(sample):
            self._bad("imu", f"imu: header.stamp: {sample.t_ns} ns does not increase")
            return
        self._last_imu_ns = sample.t_ns
        self.counters.imu += 1
        self._imu_rate_window.append(sample.t_ns)
        if len(self._imu_rate_window) > 400:
            del self._imu_rate_window[:200]
        if self.pipeline.phase is Phase.RUNNING:
            self._publish_odometry(sample.t_ns, sample.w)
        self._scale_if_updated()

    def _on_vo(self, msg: PoseWithCovarianceStamped) -> None:
        try:
            pose = pose_from_msg(msg, "vo_pose")
        except MessageError as exc:
            self._bad("vo", str(exc))
            return
        self.counters.vo += 1
        self.pipeline.add_vo(pose)  # applied once the IMU has passed its stamp
        self._scale_if_updated()

    def _scale_if_updated(self) -> None:
        n = self.pipeline.stats.updates + self.pipeline.stats.rejected_updates
        if n != self._n_updates:
            self._n_updates = n
            self._publish_scale()

    def _bad(self, kind: str, text: str) -> None:
        if kind == "imu":
            self.counters.bad_imu += 1
        else:
            self.counters.bad_vo += 1
        self.counters.last_error = text
        self.get_logger().warning(text, throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ outputs
    def _publish_odometry(self, t_ns: int, w_meas: np.ndarray) -> None:
        f = self.pipeline.filter
        x = f.x
        w_var = self.noise.gyro_noise_density**2 * self.noise.rate_hz
        msg = odometry_msg(t_ns, x.p_WI, quat_normalize(x.q_WI), x.v_WI, w_meas - x.b_g,
                           f.P[0:9, 0:9], w_var, self.frame_id, self.child_frame_id)
        self.pub_odom.publish(msg)
        self.counters.odometry += 1
        if self.pub_path is not None and self.counters.odometry % 20 == 0:
            ps = PoseStamped()
            ps.header = msg.header
            ps.pose = msg.pose.pose
            self._path.header = msg.header
            self._path.poses.append(ps)
            self.pub_path.publish(self._path)

    def _converged(self) -> bool:
        f = self.pipeline.filter
        return self.pipeline.phase is Phase.RUNNING and f.scale_sigma() < 0.05 * f.scale

    def _publish_scale(self) -> None:
        if self.pipeline.phase is not Phase.RUNNING:
            return
        f = self.pipeline.filter
        msg = Vector3Stamped()
        msg.header.stamp = ns_to_stamp(f.t_ns or 0)
        msg.header.frame_id = self.frame_id
        msg.vector.x = f.scale
        msg.vector.y = f.scale_sigma()
        msg.vector.z = 1.0 if self._converged() else 0.0
        self.pub_scale.publish(msg)

    def diagnostic_status(self) -> DiagnosticStatus:
        """Build the "scale" status: OK converged, WARN initialising/unconverged, ERROR no IMU."""
        st = self.pipeline.stats
        c = self.counters
        f = self.pipeline.filter
        running = self.pipeline.phase is Phase.RUNNING
        rate = 0.0
        w = self._imu_rate_window
        if len(w) > 10 and w[-1] > w[0]:
            rate = (len(w) - 1) / ((w[-1] - w[0]) * 1e-9)
        status = DiagnosticStatus(name="vio_ros: scale", hardware_id="vio_node")
        if c.imu == 0:
            status.level, status.message = DiagnosticStatus.ERROR, "no IMU data"
        elif not running:
            status.level = DiagnosticStatus.WARN
            status.message = f"initialising ({self.pipeline.phase.value})"
        elif not self._converged():
            status.level, status.message = DiagnosticStatus.WARN, "scale not converged"
        else:
            status.level, status.message = DiagnosticStatus.OK, "scale converged"
        values = {
            "lambda": f"{f.scale:.6f}" if running else "nan",
            "sigma_lambda": f"{f.scale_sigma():.6f}" if running else "nan",
            "converged": str(self._converged()).lower(),
            "vo_state": self.pipeline.phase.value,
            "updates": str(st.updates),
            "rejected_updates": str(st.rejected_updates),
            "reanchors": str(st.reanchors),
            "imu_messages": str(c.imu),
            "bad_imu_messages": str(c.bad_imu),
            "bad_vo_messages": str(c.bad_vo),
            "imu_gaps": str(c.imu_gaps),
            "imu_rate_hz": f"{rate:.1f}",
            "last_error": c.last_error,
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return status

    def publish_diagnostics(self) -> None:
        """Publish /diagnostics (and ~/scale)."""
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.diagnostic_status()]
        self.pub_diag.publish(msg)
        self._publish_scale()


def main(argv: list[str] | None = None) -> int:
    """Run the node: init, spin, clean shutdown on Ctrl-C/SIGTERM; bad parameters exit 2."""
    rclpy.init(args=argv if argv is not None else sys.argv)
    node: VioNode | None = None
    code = 0
    try:
        node = VioNode()
        rclpy.spin(node)
    except OptionsError as exc:
        print(f"vio_node: error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
