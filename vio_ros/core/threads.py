"""
One BLAS thread per process: the VO and the filter run their own threads on two cores.

numpy/scipy and OpenCV each load an OpenBLAS that starts one worker thread per core. On a busy
machine those workers spin while they wait for a core, and a matrix product large enough to be
split (the local BA's reduced camera system, 30x1200 by 1200x30) runs far slower than on one
thread: measured on this 2-core machine with another job running, 0.84 ms on one thread against
7.3 ms on two, and a whole local BA 15 ms against 31 ms. Inside ``vio_node`` the VO thread,
the filter and DDS are that other job. A split product also sums in another order, so the VO's
results depended on the machine's core count (one rendered drive's final lambda error 1.74 %
on one thread, 2.13 % on two).

:func:`limit_blas_threads` caps every loaded BLAS at one thread (threadpoolctl), unless the
user chose a count through ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS``
(theirs is kept). The tools and the node call it at start; it imports OpenCV first, so OpenCV's
own OpenBLAS is loaded and capped too.

:class:`HelperThreads` is the VO's own small pool for OpenCV calls that run while its Python
work goes on (``vo.helper_threads``), safe to use again after a fork.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")

_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_applied: dict[int, Any] = {}  # thread count -> its threadpoolctl handle (kept: never undone)


def limit_blas_threads(threads: int = 1) -> str:
    """
    Cap the BLAS libraries loaded in this process at ``threads`` threads.

    Returns what was done, for a log line: ``"1 thread"``, ``"kept OPENBLAS_NUM_THREADS=4"``
    (the user's choice), or ``"threadpoolctl missing"`` (then nothing is capped). Only the
    first call with a given count does the work: every tool main calls it, a bench many times.
    """
    for name in _ENV:
        if os.environ.get(name):
            return f"kept {name}={os.environ[name]}"
    done = f"{threads} thread" + ("s" if threads != 1 else "")
    if threads in _applied:
        return done
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return "threadpoolctl missing"
    import cv2  # noqa: F401  (loads OpenCV's own OpenBLAS, so that it is capped too)
    import numpy  # noqa: F401

    _applied.clear()  # a new count replaces the last one
    _applied[threads] = threadpool_limits(limits=threads, user_api="blas")
    return done


def blas_threads() -> list[int]:
    """Return the thread count of every loaded BLAS library (empty without threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return [int(i["num_threads"]) for i in threadpool_info() if i.get("user_api") == "blas"]


class HelperThreads:
    """
    A small thread pool for work that runs meanwhile (the VO's OpenCV calls release the GIL).

    Its threads start on first use; in a child forked after that, a new pool is made (a fork
    keeps no threads, and the old pool would wait on them for ever). ``workers`` 0: no pool
    (:meth:`pool` is None and callers compute in their own thread).
    """

    def __init__(self, workers: int, name: str) -> None:
        """Keep the size ``workers`` and the threads' ``name`` prefix; nothing starts yet."""
        self._workers, self._name = workers, name
        self._pool: ThreadPoolExecutor | None = None
        self._pid = os.getpid()

    def pool(self) -> ThreadPoolExecutor | None:
        """Return the thread pool, made now or made again in a forked child; None: no workers."""
        if self._workers <= 0:
            return None
        if self._pool is None or self._pid != os.getpid():
            self._pool = ThreadPoolExecutor(self._workers, thread_name_prefix=self._name)
            self._pid = os.getpid()
        return self._pool

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """Run ``fn(*args)`` on the pool, or now in the caller's thread without one."""
        pool = self.pool()
        if pool is not None:
            return pool.submit(fn, *args)
        done: Future[T] = Future()
        done.set_result(fn(*args))
        return done
