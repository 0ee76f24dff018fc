"""
The VO in a child process (``VoProcess``) and the worker that drives it.

The child must give exactly what an in-process VO gives (real KITTI 06 frames, compared pose by
pose), surface a bad frame as the same ``DataError``, survive its own death (restarted, a new
map, counted), and end with ``close``.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import real_folder

from vio_ros.core.io.errors import DataError
from vio_ros.core.io.kitti import read_kitti_dataset
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.initializer import InitAttempt
from vio_ros.core.vo.odometry import VisualOdometry, VoResult, VoState, VoStats
from vio_ros.core.vo.process import CHILD_NICE, VoProcess, VoProcessError
from vio_ros.core.vo.tracks import GyroRotation
from vio_ros.core.vo.worker import VoProcessWorker, VoWorker

# an exception on a worker's thread fails the test (it would otherwise be a warning)
pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")


def _kitti06(data_dir: Path, n: int) -> tuple[CameraModel, list[tuple[int, np.ndarray]]]:
    ds = read_kitti_dataset(real_folder(data_dir, "kitti06_snippet", "times.txt"))
    cam = CameraModel.from_config(ds.camera)
    return cam, [(int(ds.frame_ns[k]), ds.image(k)) for k in range(n)]


def test_vo_process_gives_the_in_process_vo_results_on_real_frames(data_dir: Path) -> None:
    cam, frames = _kitti06(data_dir, 20)
    local = VisualOdometry(cam)
    proc = VoProcess().configure(cam)
    try:
        tracked = 0
        for t_ns, img in frames:
            a = local.process(img, t_ns, defer_mapping=True)
            local.flush()
            b = proc.process(img, t_ns, defer_mapping=True)
            proc.flush()
            assert (b.t_ns, b.state, b.map_id, b.inliers, b.keyframe) == \
                (a.t_ns, a.state, a.map_id, a.inliers, a.keyframe)
            if a.T_VC is not None:
                assert b.T_VC is not None and b.covariance is not None
                np.testing.assert_array_equal(b.T_VC, a.T_VC)
                tracked += 1
        assert tracked >= 15  # the comparison covered a tracked stretch, not only the start
        assert 0.0 < proc.last_vo_s < 5.0
        proc.sync()  # the last keyframe's mapping, run by the child after its answer
        assert proc.stats.frames == 20 and proc.stats.keyframes == local.stats.keyframes > 1
        assert proc.init_attempt.reason == local.init_attempt.reason
        assert proc.cpu_s > 0.0
        # below the parent's priority: on full cores the node's IMU goes first
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) == \
            min(19, os.getpriority(os.PRIO_PROCESS, 0) + CHILD_NICE)
    finally:
        proc.close()
    assert not proc.alive()
    with pytest.raises(VoProcessError, match="closed"):
        proc.process(frames[0][1], frames[0][0])


def test_vo_process_refuses_a_bad_frame_and_survives_its_death(data_dir: Path) -> None:
    cam, frames = _kitti06(data_dir, 6)
    proc = VoProcess()
    try:
        with pytest.raises(VoProcessError, match="configure first"):
            proc.process(frames[0][1], frames[0][0])
        proc.configure(cam)
        with pytest.raises(DataError, match="differs from the camera"):
            proc.process(np.zeros((10, 12), np.uint8), frames[0][0])
        for t_ns, img in frames[:3]:
            proc.process(img, t_ns)
        assert proc.stats.frames == 3
        os.kill(proc._proc.pid, signal.SIGKILL)
        proc._proc.wait(5.0)
        with pytest.raises(VoProcessError, match=r"ended .*-9.*started again"):
            proc.process(frames[3][1], frames[3][0])
        assert proc.restarts == 1 and proc.alive()
        r = proc.process(frames[4][1], frames[4][0])  # the new child, configured again
        assert r.state is VoState.INITIALIZING and proc.stats.frames == 1
    finally:
        proc.close()


def test_the_worker_goes_on_after_a_vo_failure() -> None:
    """An unexpected exception in the VO is counted, the VO reset, and the next frame runs."""

    class FailingOnce:
        def __init__(self) -> None:
            self.stats = VoStats()
            self.seen: list[int] = []
            self.resets = 0

        @property
        def init_attempt(self) -> InitAttempt:
            return InitAttempt()

        def process(self, image: np.ndarray, t_ns: int, R: np.ndarray | None = None,
                    defer_mapping: bool = False, gyro: GyroRotation | None = None) -> VoResult:
            if t_ns == 1:
                raise ZeroDivisionError("boom")
            self.seen.append(t_ns)
            return VoResult(t_ns, VoState.INITIALIZING, -1)

        def flush(self) -> None:
            pass

        def reset(self) -> None:
            self.resets += 1

    vo = FailingOnce()
    w = VoWorker(vo, queue_size=8)
    img = np.zeros((4, 4), np.uint8)
    for k in range(3):
        w.submit(img, k)
    deadline = time.monotonic() + 3.0
    while w.processed + w.errors < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.stop()
    assert vo.seen == [0, 2] and w.errors == 1 and "boom" in w.last_error and vo.resets == 1
    assert [o.result.t_ns for o in w.poll()] == [0, 2]


def _wait(cond: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


def test_the_pipelined_worker_gives_every_result_in_order_and_survives_a_death(
        data_dir: Path) -> None:
    cam, frames = _kitti06(data_dir, 24)
    local = VisualOdometry(cam)
    expected = []
    for t_ns, img in frames[:16]:
        expected.append(local.process(img, t_ns, defer_mapping=True))
        local.flush()
    w = VoProcessWorker(VoProcess().configure(cam), queue_size=32, depth=2)
    try:
        for t_ns, img in frames[:16]:  # all at once: the child always has the next frame
            w.submit(img, t_ns)
        assert _wait(lambda: w.processed == 16)
        out = w.poll()
        assert [o.result.t_ns for o in out] == [r.t_ns for r in expected]
        for o, r in zip(out, expected, strict=True):
            assert o.result.state is r.state
            if r.T_VC is not None:
                assert o.result.T_VC is not None
                np.testing.assert_array_equal(o.result.T_VC, r.T_VC)
            assert o.done_s >= o.received_s and o.vo_s > 0.0
        assert w.dropped == 0 and w.errors == 0 and w.in_flight() == 0
        # the child dies: what was in flight is counted, a new child takes the next frames
        os.kill(w.proc.pid, signal.SIGKILL)
        for t_ns, img in frames[16:]:
            w.submit(img, t_ns)
        assert _wait(lambda: w.processed + w.errors + w.dropped >= 24 and w.in_flight() == 0)
        assert w.errors >= 1 and w.proc.restarts == 1 and "ended" in w.last_error
        assert w.processed >= 16 + 8 - w.errors and w.alive()
        errors = w.errors
    finally:
        assert w.stop()
    assert not w.alive() and not w.proc.alive()
    assert w.errors == errors  # a clean stop is not an error


def test_the_pipelined_worker_drops_the_oldest_waiting_frame(data_dir: Path) -> None:
    cam, frames = _kitti06(data_dir, 12)
    w = VoProcessWorker(VoProcess().configure(cam), queue_size=1, depth=1)
    try:
        for t_ns, img in frames:
            w.submit(img, t_ns)
        assert _wait(lambda: w.processed + w.dropped == 12)
        stamps = [o.result.t_ns for o in w.poll()]
        assert w.dropped >= 5 and stamps == sorted(stamps) and stamps[-1] == frames[-1][0]
    finally:
        assert w.stop()
