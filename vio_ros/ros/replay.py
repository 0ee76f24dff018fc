"""
vio_replay: publish a rosbag2's messages with their original timing (raw CDR, no re-encoding).

``vio_replay BAG [--rate R] [--clock] [--topics T ...] [--start S] [--wait-for-subscribers]``.
Messages go out in bag order at ``(t - t0) / rate`` after the start; ``--clock`` also publishes
rosgraph_msgs/Clock with the bag time (for ``use_sim_time``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock

from vio_ros.core.io.bag import open_bag, unread_counts
from vio_ros.core.io.errors import DataError
from vio_ros.ros.conversions import ns_to_stamp
from vio_ros.ros.parameters import init_ros
from vio_ros.tools.args import finite_float


def message_class(msgtype: str) -> Any:
    """Return the rclpy message class of ``pkg/msg/Name``."""
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        raise DataError(msgtype, "message type not available in this ROS install") from None


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_replay", description=__doc__)
    p.add_argument("bag", help="rosbag2 directory (mcap or sqlite3)")
    p.add_argument("--rate", type=finite_float, default=1.0, help="playback speed factor")
    p.add_argument("--clock", action="store_true", help="publish /clock with the bag time")
    p.add_argument("--topics", nargs="+", help="only these topics")
    p.add_argument("--start", type=finite_float, default=0.0, help="skip the first S seconds")
    p.add_argument("--wait-for-subscribers", action="store_true",
                   help="wait (up to 10 s) until every topic has a subscriber before playing")
    return p


class Replayer(Node):
    """Publishers for a bag's connections."""

    def __init__(self, connections: list[Any], clock: bool) -> None:
        super().__init__("vio_replay")
        self.pubs: dict[str, Any] = {}
        for c in connections:
            depth = 400 if c.msgtype == "sensor_msgs/msg/Imu" else 20
            self.pubs[c.topic] = self.create_publisher(message_class(c.msgtype), c.topic,
                                                       QoSProfile(depth=depth))
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if clock else None

    def flush(self, timeout_s: float = 2.0) -> None:
        """Wait until reliable subscribers acknowledged everything (before the process ends)."""
        from rclpy.duration import Duration

        for pub in [*self.pubs.values(), *([self.clock_pub] if self.clock_pub else [])]:
            pub.wait_for_all_acked(Duration(seconds=timeout_s))

    def wait_for_subscribers(self, timeout_s: float = 10.0) -> bool:
        """Wait until every publisher is matched (discovery takes ~0.5 s across processes)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self.pubs.values()):
                return True
            time.sleep(0.02)
        return False


def play(args: argparse.Namespace) -> dict[str, int]:
    """Publish the bag; returns the count per topic."""
    if not args.rate > 0:
        raise DataError("--rate", f"{args.rate} must be > 0")
    if args.start < 0:
        raise DataError("--start", f"{args.start} s: seconds into the bag, >= 0")
    path = Path(args.bag)
    if not (path / "metadata.yaml").exists():
        raise DataError(path, "not a rosbag2 directory (no metadata.yaml)")
    counts: dict[str, int] = {}
    with open_bag(path) as reader:
        conns = [c for c in reader.connections
                 if args.topics is None or c.topic in args.topics]
        if not conns:
            raise DataError(path, f"none of the topics {args.topics} is in the bag")
        node = Replayer(conns, args.clock)
        try:
            if args.wait_for_subscribers:
                if not node.wait_for_subscribers():
                    print("vio_replay: warning: not every topic has a subscriber",
                          file=sys.stderr)
                # the publisher sees the match first; give the subscriber's side a moment,
                # or its first best-effort messages can be lost
                time.sleep(0.3)
            t_first = reader.start_time + int(args.start * 1e9)
            wall0 = time.monotonic()
            counts = {c.topic: 0 for c in conns}
            for conn, t, raw in reader.messages(connections=conns, start=t_first):
                due = wall0 + (t - t_first) * 1e-9 / args.rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if node.clock_pub is not None:
                    node.clock_pub.publish(Clock(clock=ns_to_stamp(t)))
                node.pubs[conn.topic].publish(bytes(raw))  # raw CDR fast path
                counts[conn.topic] += 1
            node.flush()
        finally:
            node.destroy_node()
        if args.start == 0:  # the whole bag played: each topic as often as metadata.yaml lists
            for topic, n in unread_counts(conns, counts).items():
                print(f"vio_replay: warning: {path}: {topic}: {n} of the {counts[topic] + n} "
                      "messages metadata.yaml lists could not be read (the bag is damaged)",
                      file=sys.stderr)
    return counts


def main(argv: list[str] | None = None) -> int:
    """Entry point: clean on Ctrl-C; bad input -> one line and exit 2."""
    args, ros_args = build_parser().parse_known_args(argv)
    failed = init_ros([sys.argv[0], *ros_args], "vio_replay")
    if failed is not None:
        return failed
    try:
        counts = play(args)
        print("vio_replay: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        return 0
    except DataError as exc:
        print(f"vio_replay: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
