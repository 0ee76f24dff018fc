"""
Messages <-> core types, and stamps <-> integer nanoseconds (the one place they convert).

Every converter validates its input and raises :class:`MessageError` naming the topic and the
field, so the node can log, count and drop a bad message instead of failing.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from sensor_msgs.msg import CompressedImage, Image, Imu

from vio_ros.core.eskf import ImuSample
from vio_ros.core.geometry import Array, quat_normalize, quat_to_rot
from vio_ros.core.io.images import ImageError, decode_compressed_grey, decode_grey
from vio_ros.core.measurement import PoseMeasurement


class MessageError(ValueError):
    """A message that cannot be used; ``str()`` names the topic and the field."""

    def __init__(self, topic: str, field: str, problem: str) -> None:
        self.topic, self.field, self.problem = topic, field, problem
        super().__init__(f"{topic}: {field}: {problem}")


def stamp_to_ns(stamp: Time) -> int:
    """Convert a ROS ``builtin_interfaces/Time`` to integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(t_ns: int) -> Time:
    """Convert integer nanoseconds (>= 0) to a ROS ``builtin_interfaces/Time``."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def _finite(topic: str, field: str, values: Array) -> Array:
    if not np.all(np.isfinite(values)):
        raise MessageError(topic, field, "NaN or Inf")
    return values


def imu_from_msg(msg: Imu, topic: str = "imu") -> ImuSample:
    """sensor_msgs/Imu -> ImuSample (rate [rad/s] and specific force [m/s^2] in the IMU frame)."""
    w = _finite(topic, "angular_velocity", np.array(
        [msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z]))
    a = _finite(topic, "linear_acceleration", np.array(
        [msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z]))
    return ImuSample(stamp_to_ns(msg.header.stamp), w, a)


def image_from_msg(msg: Image, topic: str = "image",
                   mono16_bits: int = 16) -> tuple[int, NDArray[np.uint8]]:
    """
    sensor_msgs/Image -> (stamp [ns], grey image (H, W) uint8); numpy only, no cv_bridge.

    ``mono16_bits``: the significant bits of mono16 pixels (see :func:`decode_grey`).
    """
    try:
        grey = decode_grey(msg.encoding, msg.height, msg.width, msg.step, msg.data,
                           bool(msg.is_bigendian), mono16_bits)
    except ImageError as exc:
        raise MessageError(topic, exc.field, exc.problem) from None
    return stamp_to_ns(msg.header.stamp), grey


def compressed_image_from_msg(msg: CompressedImage, topic: str = "image/compressed"
                              ) -> tuple[int, NDArray[np.uint8]]:
    """sensor_msgs/CompressedImage (JPEG, PNG) -> (stamp [ns], grey image (H, W) uint8)."""
    try:
        grey = decode_compressed_grey(msg.data)
    except ImageError as exc:
        raise MessageError(topic, exc.field, exc.problem) from None
    return stamp_to_ns(msg.header.stamp), grey


def pose_from_msg(msg: PoseWithCovarianceStamped, topic: str = "vo_pose",
                  map_id: int = 0) -> PoseMeasurement:
    """
    geometry_msgs/PoseWithCovarianceStamped (camera pose T_VC, VO units) -> PoseMeasurement.

    The covariance (x y z rotX rotY rotZ, rotation in the parent frame V) becomes R; an all-zero
    covariance means "not given" (R = None: the filter uses its configured noise).
    """
    p = msg.pose.pose.position
    o = msg.pose.pose.orientation
    pos = _finite(topic, "pose.pose.position", np.array([p.x, p.y, p.z]))
    q = _finite(topic, "pose.pose.orientation", np.array([o.w, o.x, o.y, o.z]))
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-2:
        raise MessageError(topic, "pose.pose.orientation", f"quaternion norm {n:.4f} is not 1")
    cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
    _finite(topic, "pose.covariance", cov)
    R = None
    if np.any(cov != 0.0):
        R = 0.5 * (cov + cov.T)
        if np.min(np.linalg.eigvalsh(R)) <= 0.0:
            raise MessageError(topic, "pose.covariance", "not positive definite")
    return PoseMeasurement(stamp_to_ns(msg.header.stamp), pos, quat_normalize(q), R, map_id)


def vo_pose_msg(z: PoseMeasurement, frame_id: str) -> PoseWithCovarianceStamped:
    """Convert a camera pose T_VC (VO units) to geometry_msgs/PoseWithCovarianceStamped."""
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(z.t_ns)
    msg.header.frame_id = frame_id
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = (float(v) for v in z.p_VC)
    o.w, o.x, o.y, o.z = (float(v) for v in z.q_VC)
    if z.R is not None:
        msg.pose.covariance = np.asarray(z.R, dtype=np.float64).reshape(-1).tolist()
    return msg


def odometry_msg(t_ns: int, p_WI: Array, q_WI: Array, v_WI: Array, w_I: Array,
                 P_pvth: Array, w_var: float, frame_id: str = "odom",
                 child_frame_id: str = "base_link") -> Odometry:
    """
    Build nav_msgs/Odometry of the body in W.

    ``P_pvth`` (9x9): covariance of (dp, dv, dth) [m, m/s, rad] with the attitude error global
    (in W, as REP-103 wants for the pose: x y z rotX rotY rotZ in ``frame_id``). The twist is in
    the child (body) frame: v_I = R_WI^T v_WI, w_I as given, ``w_var`` [rad^2/s^2] per axis.
    """
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(t_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p_WI)
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = (
        float(v) for v in q_WI)
    P = 0.5 * (np.asarray(P_pvth) + np.asarray(P_pvth).T)
    pose_cov = np.zeros((6, 6))
    pose_cov[0:3, 0:3] = P[0:3, 0:3]
    pose_cov[0:3, 3:6] = P[0:3, 6:9]
    pose_cov[3:6, 0:3] = P[6:9, 0:3]
    pose_cov[3:6, 3:6] = P[6:9, 6:9]
    msg.pose.covariance = pose_cov.reshape(-1).tolist()
    R = quat_to_rot(q_WI)
    v_I = R.T @ v_WI
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = (float(v) for v in v_I)
    tw.angular.x, tw.angular.y, tw.angular.z = (float(v) for v in w_I)
    twist_cov = np.zeros((6, 6))
    twist_cov[0:3, 0:3] = R.T @ P[3:6, 3:6] @ R
    twist_cov[3:6, 3:6] = np.eye(3) * w_var
    msg.twist.covariance = twist_cov.reshape(-1).tolist()
    return msg


def quaternion_is_valid(msg: Odometry) -> bool:
    """Tell whether the odometry orientation is a finite unit quaternion."""
    o = msg.pose.pose.orientation
    n = math.sqrt(o.w * o.w + o.x * o.x + o.y * o.y + o.z * o.z)
    return math.isfinite(n) and abs(n - 1.0) < 1e-6
