"""
The ``vio_node`` entry point: stops cleanly from the first moment, imports included.

Importing the node (numpy, OpenCV, rclpy) takes about a second; a SIGINT or SIGTERM in that
time would print a KeyboardInterrupt traceback from deep inside an import. This module imports
nothing heavy: it turns both signals into a quiet exit first, then imports and runs the node,
whose ``rclpy.init`` installs rclpy's own handlers.
"""

from __future__ import annotations

import signal
from types import FrameType


def _quiet_exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(0)


def main(argv: list[str] | None = None) -> int:
    """Run vio_node; a stop before rclpy takes the signals over exits 0 without a traceback."""
    signal.signal(signal.SIGINT, _quiet_exit)
    signal.signal(signal.SIGTERM, _quiet_exit)
    from vio_ros.ros import vio_node

    return vio_node.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
