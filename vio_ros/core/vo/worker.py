"""
The VO on its own thread, between bounded queues (used by the node; no ROS here).

Frames go in through :meth:`VoWorker.submit`; when the VO falls behind, the oldest waiting frame
is dropped (and counted), so the VO always works on the newest images and memory stays bounded.
Results come back through :meth:`VoWorker.poll` in order; ``notify`` (e.g. a ROS guard
condition's ``trigger``) is called after each result so the consumer can pick it up at once. A
keyframe's mapping work (triangulation, detection, local BA) runs after its pose went out, so
the pose's latency is the tracking time only.

The VO itself is either a :class:`VisualOdometry` (run on the worker's thread) or a
:class:`~vio_ros.core.vo.process.VoProcess` (run in a child process, the worker's thread only
waiting for it). A frame the VO refuses (:class:`DataError`) or fails on is counted in
``errors`` with its text in ``last_error``; after a failure the VO starts a new map, and the
worker goes on with the next frame.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.geometry import Array
from vio_ros.core.io.errors import DataError
from vio_ros.core.vo.initializer import InitAttempt
from vio_ros.core.vo.odometry import VoResult, VoStats
from vio_ros.core.vo.process import VoProcess, VoProcessError
from vio_ros.core.vo.tracks import GyroRotation


class VoBackend(Protocol):
    """What the worker needs of a VO (:class:`VisualOdometry` or ``VoProcess``)."""

    @property
    def stats(self) -> VoStats: ...

    @property
    def init_attempt(self) -> InitAttempt: ...

    def process(self, image: NDArray[np.uint8], t_ns: int, R_prev_cur: Array | None = None,
                defer_mapping: bool = False, gyro: GyroRotation | None = None) -> VoResult: ...

    def flush(self) -> None: ...

    def reset(self) -> None: ...


@dataclass
class Frame:
    """
    One frame for the VO.

    Grey image, stamp [ns], rotation prior, wall time it arrived [s], and the bias-free gyro
    rotation for the local BA (``ba_gyro_prior``).
    """

    image: NDArray[np.uint8]
    t_ns: int
    R_prev_cur: Array | None
    received_s: float
    gyro: GyroRotation | None = None


@dataclass
class WorkerOutput:
    """A VO result with the frame's arrival and completion wall times [s] (time.monotonic)."""

    result: VoResult
    received_s: float
    done_s: float
    vo_s: float


class VoWorker:
    """Run a VO (see :class:`VoBackend`) from a thread; ``queue_size`` frames wait at most."""

    def __init__(self, vo: VoBackend, queue_size: int = 2,
                 notify: Callable[[], None] | None = None) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.vo = vo
        self._in: deque[Frame] = deque()
        self._size = queue_size
        self._out: deque[WorkerOutput] = deque()
        self._cv = threading.Condition()
        self._stop = False
        self._notify = notify
        self.dropped = 0
        self.processed = 0
        self.errors = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name="vio_ros_vo", daemon=True)
        self._start_threads()

    def _start_threads(self) -> None:
        self._thread.start()

    def submit(self, image: NDArray[np.uint8], t_ns: int, R_prev_cur: Array | None = None,
               gyro: GyroRotation | None = None) -> bool:
        """Queue a frame; returns False when an older waiting frame had to be dropped."""
        frame = Frame(image, t_ns, R_prev_cur, time.monotonic(), gyro)
        with self._cv:
            dropped = False
            while len(self._in) >= self._size:
                old = self._in.popleft()
                # the dropped frame's rotation is not lost: fold it into the next prior
                nxt = frame if not self._in else self._in[0]
                if old.R_prev_cur is not None and nxt.R_prev_cur is not None:
                    nxt.R_prev_cur = old.R_prev_cur @ nxt.R_prev_cur
                else:
                    nxt.R_prev_cur = None
                nxt.gyro = old.gyro.then(nxt.gyro) \
                    if old.gyro is not None and nxt.gyro is not None else None
                self.dropped += 1
                dropped = True
            self._in.append(frame)
            self._cv.notify()
        return not dropped

    def poll(self) -> list[WorkerOutput]:
        """Take every finished result (oldest first)."""
        out = []
        with self._cv:
            while self._out:
                out.append(self._out.popleft())
        return out

    @property
    def stats(self) -> VoStats:
        """Return the VO's counters (for a ``VoProcess``: as of its last reply)."""
        return self.vo.stats

    @property
    def init_attempt(self) -> InitAttempt:
        """Return what the VO's last initialisation attempt saw."""
        return self.vo.init_attempt

    def alive(self) -> bool:
        """Return True while the worker's thread runs."""
        return self._thread.is_alive()

    def pending(self) -> int:
        """Frames waiting for the VO."""
        with self._cv:
            return len(self._in)

    def stop(self, timeout_s: float = 5.0) -> bool:
        """
        Stop the thread after the frame in progress; True if it ended in time.

        Then the VO is closed if it has ``close`` (a ``VoProcess``: its child ends).
        """
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout_s)
        close = getattr(self.vo, "close", None)
        if close is not None:
            close()
        return not self._thread.is_alive()

    def _count(self, exc: Exception, frames: int = 1) -> None:
        """Count ``frames`` frames lost to ``exc`` and keep its text (callers hold the lock)."""
        self.errors += frames
        self.last_error = str(exc) or type(exc).__name__

    def _failed(self, exc: Exception) -> None:
        """Count a frame the VO refused or failed on; after a failure it starts a new map."""
        with self._cv:
            self._count(exc)
        if isinstance(exc, DataError) or getattr(exc, "vo_reset", False):
            return  # refused before it changed anything, or the VO has started a new map
        try:
            self.vo.reset()
        except Exception as again:  # e.g. a VO process that ended for good
            self.last_error += f"; reset failed: {again}"

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._in and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                frame = self._in.popleft()
            start = time.monotonic()
            try:
                result = self.vo.process(frame.image, frame.t_ns, frame.R_prev_cur,
                                         defer_mapping=True, gyro=frame.gyro)
            except Exception as exc:  # counted; the thread must go on
                self._failed(exc)
                continue
            done = time.monotonic()
            with self._cv:
                self._out.append(WorkerOutput(result, frame.received_s, done, done - start))
                self.processed += 1
            if self._notify is not None:
                self._notify()
            try:
                self.vo.flush()  # the keyframe's mapping, after the pose went out
            except Exception as exc:  # counted; the thread must go on
                self._failed(exc)


class VoProcessWorker(VoWorker):
    """
    Run a ``VoProcess`` as :class:`VoWorker` runs a VO, pipelined.

    Up to ``depth`` frames are in the child at once (one being processed, the next already
    sent), so the child never waits for this process to hand it the next frame. A sender thread
    sends frames, a receiver thread takes the results in order (both wait with the interpreter
    lock released). Frames beyond those wait in the bounded queue as with :class:`VoWorker`
    (the oldest dropped, its rotation kept).

    If the child dies, the frames in flight are counted in ``errors`` and the new child starts
    a new map. :meth:`stop` waits for the frames in flight, then closes the process.
    """

    def __init__(self, vo: VoProcess, queue_size: int = 2,
                 notify: Callable[[], None] | None = None, depth: int = 2) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.proc = vo
        self._depth = depth
        self._flight: deque[_InFlight] = deque()  # sent, result not yet back (oldest first)
        self._receiver = threading.Thread(target=self._receive_loop, name="vio_ros_vo_results",
                                          daemon=True)
        super().__init__(vo, queue_size, notify)

    def _start_threads(self) -> None:
        self._receiver.start()
        self._thread.start()

    def alive(self) -> bool:
        """Return True while both threads run."""
        return self._thread.is_alive() and self._receiver.is_alive()

    def in_flight(self) -> int:
        """Frames sent to the child whose results are not back."""
        with self._cv:
            return len(self._flight)

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Stop sending, wait for the frames in flight, close the process; True if in time."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout_s)
        with self._cv:
            while self._flight and time.monotonic() < deadline:
                self._cv.wait(max(0.0, deadline - time.monotonic()))
        self.proc.close()
        self._receiver.join(max(0.1, deadline - time.monotonic()))
        return not self._thread.is_alive() and not self._receiver.is_alive()

    def _run(self) -> None:  # the sender
        while True:
            with self._cv:
                while not self._stop and not (self._in and len(self._flight) < self._depth):
                    self._cv.wait()
                if self._stop:
                    return
                frame = self._in.popleft()
                entry = _InFlight(frame)
                self._flight.append(entry)  # counted now, so the depth holds while it is sent
            try:
                with self.proc.sending() as generation:
                    entry.generation = generation
                    self.proc.send_frame(frame.image, frame.t_ns, frame.R_prev_cur,
                                         gyro=frame.gyro)
            except VoProcessError as exc:  # the child is gone: the receiver starts a new one
                with self._cv:
                    if self._forget(entry):
                        self._count(exc)
                    self._cv.notify_all()
                time.sleep(0.01)

    def _forget(self, entry: _InFlight) -> bool:
        """Remove ``entry`` from the frames in flight (caller holds the lock); False if gone."""
        for k, e in enumerate(self._flight):
            if e is entry:
                del self._flight[k]
                return True
        return False

    def _receive_loop(self) -> None:
        while True:
            try:
                result = self.proc.receive_result()
            except VoProcessError as exc:
                with self._cv:
                    if exc.ended:  # the frames sent to the child that ended are lost
                        lost = [e for e in self._flight if e.generation == exc.generation]
                        for e in lost:
                            self._forget(e)
                        # a death counts once even with nothing in flight; a close does not
                        self._count(exc, len(lost) if self.proc.closed else max(1, len(lost)))
                    else:
                        if self._flight:
                            self._flight.popleft()
                        self._count(exc)
                    self._cv.notify_all()
                if exc.ended and self.proc.closed:
                    return
                continue
            except DataError as exc:
                with self._cv:
                    if self._flight:
                        self._flight.popleft()
                    self._count(exc)
                    self._cv.notify_all()
                continue
            done = time.monotonic()
            with self._cv:
                frame = self._flight.popleft().frame
                self._out.append(WorkerOutput(result, frame.received_s, done, self.proc.last_vo_s))
                self.processed += 1
                self._cv.notify_all()
            if self._notify is not None:
                self._notify()
            try:
                self.proc.flush()  # raises if the previous keyframe's mapping failed
            except VoProcessError as exc:
                with self._cv:
                    self._count(exc)


@dataclass
class _InFlight:
    """A frame sent to the VO process, and to which child (its ``restarts`` count)."""

    frame: Frame
    generation: int = -1
