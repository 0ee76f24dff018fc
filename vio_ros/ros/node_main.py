"""
The ``vio_node`` entry point: stops cleanly from the first moment, imports included.

Importing the node (numpy, scipy, OpenCV, rclpy) takes about a second. An exception raised by a
signal handler inside that time lands inside some module's import: inside a C extension's
initialisation it turns into ``ImportError: initialization failed`` with a traceback and exit 1,
and inside a bare ``except:`` (OpenCV's loader has two) it is swallowed, so the node starts and
runs on. Under load, 13 and 5 of 1444 random stops went these ways. So SIGINT and SIGTERM are
blocked while the node's modules load, ``rclpy.init`` installs rclpy's signal handlers and the
executor is built (see :func:`vio_ros.ros.vio_node.start`); a stop that came in meanwhile is
taken right after, by rclpy's handler.

rclpy's handler shuts the context down (the node then ends its spin and stops) and calls the
Python handler after it. That one must then do nothing: an exception it raised lands wherever
the main thread is, and inside a weakref callback or a ``__del__`` Python prints it as
"Exception ignored ... Traceback" and runs on (1 of 20 random stops in one CI run). Only when
``rclpy.init`` failed, so that rclpy has no handler, does a stop end the process, as a quiet exit 0.
"""

from __future__ import annotations

import signal
import sys
from types import FrameType

_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}
_rclpy_has_the_signals = False


def _on_stop(signum: int, frame: FrameType | None) -> None:
    """Exit 0 before rclpy has its signal handlers; after that, leave the stop to rclpy's."""
    if not _rclpy_has_the_signals:
        raise SystemExit(0)


def main(argv: list[str] | None = None) -> int:
    """Run vio_node; a stop at any moment exits 0 without a traceback."""
    global _rclpy_has_the_signals
    signal.signal(signal.SIGINT, _on_stop)
    signal.signal(signal.SIGTERM, _on_stop)
    signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        from vio_ros.ros import vio_node

        started = vio_node.start(argv if argv is not None else sys.argv)
        _rclpy_has_the_signals = not isinstance(started, int)
    finally:
        # a signal that came while blocked is delivered here: to rclpy's handler once it has
        # one, else to _on_stop, outside any import
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    if isinstance(started, int):
        return started
    return vio_node.run(started)


if __name__ == "__main__":
    raise SystemExit(main())
