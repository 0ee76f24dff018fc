"""
The VO in a child process, behind the same calls as :class:`VisualOdometry` (no ROS here).

Python runs one thread at a time. In the node, the executor thread (IMU propagation, odometry at
IMU rate) and a VO thread share that lock; on a 2-core machine the VO thread then waits for it
after every OpenCV or numpy call, the VO falls behind and the node drops frames. In a child
process the VO has an interpreter of its own and runs on the other core.

:class:`VoProcess` starts the child at once (importing OpenCV and numpy there takes 1-2 s, so a
node starts it before the first image arrives); :meth:`VoProcess.configure` then gives it the
camera and the options. :class:`~vio_ros.core.vo.worker.VoWorker` drives it exactly as it drives
an in-process :class:`VisualOdometry`: ``process`` sends one frame and waits for its result
(the waiting thread holds no lock); a keyframe's deferred mapping runs in the child right after
its answer, without a request of its own; ``reset`` starts a new map. Errors in the child come
back as exceptions of the same kind (:class:`DataError` for a bad frame,
:class:`VoProcessError` for anything else); if the child dies it is started again with a new
map, and the call raises :class:`VoProcessError`.

Two ways to drive it: the node's :class:`~vio_ros.core.vo.worker.VoProcessWorker` keeps two
frames in the child at once with :meth:`VoProcess.send_frame` / :meth:`VoProcess.receive_result`;
the blocking ``process`` / ``reset`` calls make it a drop-in for an in-process VO anywhere else
(``VoWorker``, a script), and the tests compare the two paths.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import Array
from vio_ros.core.io.errors import DataError
from vio_ros.core.options import VoOptions
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.initializer import InitAttempt
from vio_ros.core.vo.odometry import VisualOdometry, VoResult, VoStats
from vio_ros.core.vo.tracks import GyroRotation

# The child is a fresh interpreter (``python -m vio_ros.core.vo.process FD``), not a fork (forking
# a process that runs ROS threads is unsafe) nor a multiprocessing spawn (which would import the
# parent's main script again in the child). Requests and replies are pickled over a socket pair.


# The child's scheduling priority below the node's (nice +5). Only matters when both cores are
# full: then the node's executor (IMU propagation, odometry) goes first, and the VO falls behind
# and drops frames, instead of the node losing IMU messages (measured at 2x, `make soak`: 129 of
# 360 201 IMU messages lost and an odometry gap of 90 ms at equal priority).
CHILD_NICE = 5


class VoProcessError(RuntimeError):
    """
    The VO failed in the child process (its text says how), or the child ended.

    With ``ended`` every request in flight is lost, and a new child was started unless the
    process was closed.
    """

    vo_reset = True  # the child has started a new map (or a new child did): no reset needed

    def __init__(self, text: str, ended: bool = False, generation: int = -1) -> None:
        super().__init__(text)
        self.ended = ended
        self.generation = generation  # with ended: the child that ended (``restarts`` then)


def _failure_text() -> str:
    return ("the VO failed (a new map follows): "
            + traceback.format_exc(limit=-3).strip().replace("\n", " | "))


def _child_main(conn: Connection) -> None:
    """
    Run the child's loop: one request in, one reply out, until "stop" or the parent is gone.

    A frame processed with ``defer_mapping`` is answered first; its keyframe mapping then runs
    at once, before the next request is read (the parent need not ask for it). A failure there
    resets the VO, and its text comes with the next reply (``note``).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    with contextlib.suppress(OSError):
        os.nice(CHILD_NICE)
    from vio_ros.core.threads import limit_blas_threads

    limit_blas_threads()
    vo: VisualOdometry | None = None
    note = ""  # a mapping failure, for the next reply
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "stop":
            return
        reply: tuple[Any, ...]
        mapping = False
        t0 = time.perf_counter()
        try:
            if kind == "configure":
                vo = VisualOdometry(msg[1], msg[2])
                reply = ("ok", None)
            elif kind == "sync":
                reply = ("ok", None)
            elif vo is None:
                reply = ("error", "the VO process has no camera yet (configure first)")
            elif kind == "frame":
                reply = ("ok", vo.process(msg[1], msg[2], msg[3], defer_mapping=msg[4],
                                          gyro=msg[5]))
                mapping = bool(msg[4])
            elif kind == "reset":
                vo.reset()
                reply = ("ok", None)
            else:
                reply = ("error", f"unknown request {kind!r}")
        except DataError as exc:
            reply = ("data_error", exc.path, exc.detail, exc.line)
        except Exception:  # reported to the parent, the child goes on
            if vo is not None:
                vo.reset()
            reply = ("error", _failure_text())
        stats = vo.stats if vo is not None else VoStats()
        attempt = vo.init_attempt if vo is not None else InitAttempt()
        try:
            conn.send((*reply, stats, attempt, time.process_time(),
                       time.perf_counter() - t0, note))
        except (EOFError, OSError):
            return
        note = ""
        if mapping and vo is not None:
            try:
                vo.flush()
            except Exception:  # the next reply says so
                vo.reset()
                note = _failure_text()


class VoProcess:
    """
    :class:`VisualOdometry` run in a child process; the calls block until the child answers.

    ``stats`` and ``init_attempt`` are the child's, as of its last reply (:meth:`sync` brings
    them up to date); ``cpu_s`` is the child's CPU time [s] as of its last reply (plus that of
    children it replaced); ``last_vo_s`` the child's time [s] on the last request (a frame's
    tracking, without the transfer); ``restarts`` counts the times the child died and was
    started again.
    """

    def __init__(self) -> None:
        self.stats = VoStats()
        self.init_attempt = InitAttempt()
        self.restarts = 0
        self.last_vo_s = 0.0
        self._mapping_error = ""  # a deferred mapping's failure, raised by flush()
        self._config: tuple[CameraModel, VoOptions] | None = None
        self._cpu_done_s = 0.0  # children that ended
        self._cpu_s = 0.0
        self._closed = False
        self._reply_due = False  # configure's reply, read before the next call
        self._lock = threading.RLock()  # one writer at a time (send_frame vs. a restart)
        self._start()

    @property
    def camera(self) -> CameraModel:
        """Return the camera the child was configured with."""
        if self._config is None:
            raise VoProcessError("the VO process has no camera yet (configure first)")
        return self._config[0]

    @property
    def cpu_s(self) -> float:
        """CPU time [s] the child (and any it replaced) used, as of its last reply."""
        return self._cpu_done_s + self._cpu_s

    @property
    def closed(self) -> bool:
        """Return True once :meth:`close` was called."""
        return self._closed

    @property
    def pid(self) -> int:
        """Return the child's process id."""
        return self._proc.pid

    def alive(self) -> bool:
        """Return True while the child process runs."""
        return self._proc.poll() is None

    def configure(self, camera: CameraModel, options: VoOptions | None = None) -> VoProcess:
        """
        Give the child its camera and options (a new :class:`VisualOdometry`); returns self.

        Does not wait for the child (it may still be starting): its answer is read by the next
        call, which raises if the child could not build the VO.
        """
        opts = options or VoOptions()
        opts.validate()  # a bad option is the caller's error, raised here, not in the child
        with self._lock:
            self._config = (camera, opts)
            try:
                self._conn.send(("configure", camera, opts))
                self._reply_due = True
            except (EOFError, OSError):
                self._reply_due = False  # the next call finds the child gone and restarts it
        return self

    def process(self, image: NDArray[np.uint8], t_ns: int, R_prev_cur: Array | None = None,
                defer_mapping: bool = False, gyro: GyroRotation | None = None) -> VoResult:
        """Process one frame in the child (see :meth:`VisualOdometry.process`)."""
        out = self._call(("frame", image, int(t_ns), R_prev_cur, bool(defer_mapping), gyro))
        assert isinstance(out, VoResult)
        return out

    @contextlib.contextmanager
    def sending(self) -> Iterator[int]:
        """
        Hold the sending side; yield the child's generation (``restarts``).

        What is sent inside goes to that child (no restart can come between), for a caller that
        records what it sent.
        """
        with self._lock:
            yield self.restarts

    def send_frame(self, image: NDArray[np.uint8], t_ns: int, R_prev_cur: Array | None = None,
                   defer_mapping: bool = True, gyro: GyroRotation | None = None) -> None:
        """
        Send one frame without waiting for its result.

        :meth:`receive_result` reads the results in order, on another thread. Raises
        :class:`VoProcessError` (``ended``) if the child is gone; the receiving side then finds
        it gone too and starts a new one.
        """
        with self._lock:
            if self._closed:
                raise VoProcessError("the VO process was closed", ended=True)
            try:
                self._conn.send(("frame", image, int(t_ns), R_prev_cur, bool(defer_mapping),
                                 gyro))
            except (EOFError, OSError) as exc:
                raise VoProcessError(f"the VO process ended: {exc}", ended=True,
                                     generation=self.restarts) from exc

    def receive_result(self) -> VoResult:
        """
        Return the next frame's result (blocks).

        Raises what the child raised for that frame, or :class:`VoProcessError` with ``ended``
        when the child died (a new one is started) or the process was closed.
        """
        if self._reply_due:
            self._reply_due = False
            self._receive()  # configure's answer
        out = self._receive()
        if not isinstance(out, VoResult):
            raise VoProcessError(f"the VO process answered a frame with {out!r}")
        return out

    def flush(self) -> None:
        """
        Raise :class:`VoProcessError` if an earlier keyframe's deferred mapping failed.

        The child runs a deferred frame's keyframe work by itself right after its answer (and
        starts a new map if it fails). This does not wait; see :meth:`sync`.
        """
        if self._mapping_error:
            text, self._mapping_error = self._mapping_error, ""
            raise VoProcessError(text)

    def sync(self) -> None:
        """
        Wait until the child has done all earlier work; ``stats`` are then current.

        Right after the start: wait until the child has imported the VO and answers.
        """
        self._call(("sync",))

    def reset(self) -> None:
        """Drop the child's map; initialisation starts again with the next frame."""
        self._call(("reset",))

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the child (terminated if it does not end within ``timeout_s``)."""
        if self._closed:
            return
        with self._lock:
            self._closed = True
            with contextlib.suppress(EOFError, OSError):
                self._conn.send(("stop",))
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout_s)
        # only now: a thread still reading sees the child's end (EOF), not a handle gone mid-read
        with self._lock:
            self._conn.close()

    # ------------------------------------------------------------------ internals
    def _start(self) -> None:
        parent, child = socket.socketpair()
        fd = child.fileno()
        env = os.environ.copy()  # the child finds this very package, however it was found here
        root = str(Path(__file__).resolve().parents[3])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        # a session of its own: a terminal's Ctrl-C goes to the parent, which ends the child
        self._proc = subprocess.Popen([sys.executable, "-m", "vio_ros.core.vo.process", str(fd)],
                                      pass_fds=(fd,), stdin=subprocess.DEVNULL, env=env,
                                      start_new_session=True)
        child.close()
        self._conn = Connection(parent.detach())
        self._cpu_s = 0.0

    def _restart(self) -> str:
        with self._lock:
            return self._restart_locked()

    def _restart_locked(self) -> str:
        if self._closed:  # close() ended it while a call waited: no new child
            return "the VO process was closed"
        self._conn.close()
        try:
            code: int | None = self._proc.wait(1.0)
        except subprocess.TimeoutExpired:  # it answers no more but runs: end it
            self._proc.kill()
            code = self._proc.wait(1.0)
        self._cpu_done_s += self._cpu_s
        self.restarts += 1
        self._start()
        self._reply_due = False
        if self._config is not None:
            self._call(("configure", *self._config))
        return f"the VO process ended (exit code {code}); started again with a new map"

    def _call(self, msg: tuple[Any, ...]) -> object:
        if self._closed:
            raise VoProcessError("the VO process was closed", ended=True)
        if self._reply_due:
            self._reply_due = False
            self._receive()  # configure's answer
        gen = self.restarts
        try:
            with self._lock:
                self._conn.send(msg)
        except (EOFError, OSError) as exc:
            raise VoProcessError(self._restart(), ended=True, generation=gen) from exc
        return self._receive()

    def _receive(self) -> object:
        gen = self.restarts
        try:
            reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise VoProcessError(self._restart(), ended=True, generation=gen) from exc
        *head, self.stats, self.init_attempt, self._cpu_s, self.last_vo_s, note = reply
        if note:
            self._mapping_error = note
        if head[0] == "data_error":
            raise DataError(head[1], head[2], head[3])
        if head[0] == "error":
            raise VoProcessError(head[1])
        return head[1]


if __name__ == "__main__":
    _child_main(Connection(int(sys.argv[1])))
