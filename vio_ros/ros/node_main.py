"""
The ``vio_node`` entry point: stops cleanly from the first moment, imports included.

Importing the node (numpy, scipy, OpenCV, rclpy) takes about a second. An exception raised by a
signal handler inside that time lands inside some module's import: inside a C extension's
initialisation it turns into ``ImportError: initialization failed`` with a traceback and exit 1,
and inside a bare ``except:`` (OpenCV's loader has two) it is swallowed, so the node starts and
runs on. Under load, 13 and 5 of 1444 random stops went these ways. So SIGINT and SIGTERM are
blocked while the node's modules load, and a stop that came in meanwhile is taken right after,
as a quiet exit 0 (0 of 1048 such stops failed). From there on a signal raises
``SystemExit(0)`` until ``rclpy.init`` installs rclpy's own handlers.
"""

from __future__ import annotations

import signal
from types import FrameType

_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _quiet_exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(0)


def main(argv: list[str] | None = None) -> int:
    """Run vio_node; a stop before rclpy takes the signals over exits 0 without a traceback."""
    signal.signal(signal.SIGINT, _quiet_exit)
    signal.signal(signal.SIGTERM, _quiet_exit)
    signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        from vio_ros.ros import vio_node
    finally:
        # a signal that came while blocked is delivered here: _quiet_exit, outside any import
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    return vio_node.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
