"""
The ``odom -> base_link`` transform on ``/tf``, from a full ROS install or the PyPI-only one.

With a full ROS 2 install, :class:`tf2_ros.TransformBroadcaster` sends it. The PyPI wheels of
ROS 2 Jazzy publish neither tf2_ros nor tf2_msgs; ``make install`` then generates
``tf2_msgs/TFMessage`` from its ``.msg`` into the venv (``interfaces/``), and the node publishes
it on ``/tf`` itself with the QoS tf2_ros uses (reliable, keep last 100, volatile). Where
neither is importable, :func:`make_tf_sender` returns None with the reason, which the node logs
once at start-up.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: what tf2_ros.TransformBroadcaster uses for /tf
TF_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def transform_from_odometry(msg: Odometry) -> TransformStamped:
    """
    Build the transform ``msg.header.frame_id -> msg.child_frame_id`` of an odometry message.

    The translation and rotation are the odometry pose (the body in the odometry frame), with
    the odometry message's stamp.
    """
    tf = TransformStamped()
    tf.header = msg.header
    tf.child_frame_id = msg.child_frame_id
    p = msg.pose.pose.position
    tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = (
        p.x, p.y, p.z)
    tf.transform.rotation = msg.pose.pose.orientation
    return tf


def make_tf_sender(node: Node) -> tuple[Callable[[TransformStamped], None] | None, str]:
    """
    Return a function that sends one transform on ``/tf`` and the name of its backend.

    The backend is ``tf2_ros`` (full ROS install), ``tf2_msgs`` (the generated message, published
    by the node) or, when neither can be imported, None with the reason as the second element.
    """
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError:
        pass
    else:
        broadcaster = TransformBroadcaster(node)
        return broadcaster.sendTransform, "tf2_ros"
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError as exc:
        return None, (f"neither tf2_ros nor tf2_msgs can be imported ({exc}); run `make install` "
                      "to generate tf2_msgs, or source a full ROS 2 install")
    pub: Any = node.create_publisher(TFMessage, "/tf", TF_QOS)

    def send(tf: TransformStamped) -> None:
        pub.publish(TFMessage(transforms=[tf]))

    return send, "tf2_msgs"
