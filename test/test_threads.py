"""BLAS on one thread in the tools, the node and the tests (vio_ros.core.threads)."""

from __future__ import annotations

import ast
import subprocess
import sys

import pytest

from vio_ros.core.threads import blas_threads, limit_blas_threads


def test_the_suite_runs_every_blas_on_one_thread() -> None:
    threads = blas_threads()
    assert len(threads) >= 2  # numpy's OpenBLAS and OpenCV's own
    assert set(threads) == {1}


def test_a_user_chosen_thread_count_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert limit_blas_threads() == "kept OMP_NUM_THREADS=3"


_CHILD = """
import os
for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.pop(name, None)
import cv2, numpy
from threadpoolctl import threadpool_limits
from vio_ros.core.threads import blas_threads
from vio_ros.tools.common import cli
threadpool_limits(limits=2, user_api="blas")
before = blas_threads()
cli(lambda argv: 0)([])
print(repr((before, blas_threads())))
"""


def test_every_tool_caps_blas_when_it_starts() -> None:
    """A fresh process with BLAS at 2 threads: a ``cli`` main brings every library to 1."""
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    before, after = ast.literal_eval(out.strip().splitlines()[-1])
    assert len(before) >= 2 and set(before) == {2}
    assert len(after) == len(before) and set(after) == {1}


def test_helper_threads_work_again_in_a_forked_child() -> None:
    """A pool used before a fork is made again in the child (the old one's threads are gone)."""
    import os
    import time

    from vio_ros.core.threads import HelperThreads

    helpers = HelperThreads(2, "test-helper")
    pool = helpers.pool()
    assert pool is not None and pool.submit(lambda: 41 + 1).result(timeout=5) == 42
    assert HelperThreads(0, "none").pool() is None
    assert HelperThreads(0, "none").submit(max, 2, 3).result() == 3  # run now, no pool
    pid = os.fork()
    if pid == 0:  # the child: exit code 0 only if the pool answers
        try:
            child = helpers.pool()
            ok = child is not None and child is not pool and \
                child.submit(lambda: 7).result(timeout=5) == 7
        except BaseException:
            ok = False
        os._exit(0 if ok else 1)
    deadline = time.monotonic() + 20.0
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            pytest.fail("the forked child's helper pool never answered")
        time.sleep(0.05)
    assert os.waitstatus_to_exitcode(status) == 0
    assert helpers.pool() is pool  # the parent keeps its own
