"""
The points that left the VO's bundle-adjustment window, kept so they can be found again.

:class:`RetiredPoints` stores them column-wise (positions, descriptors, the keyframe that
retired them) in the order they were retired, so selecting those in view of a keyframe is a
few array operations over all of them instead of a loop over a dictionary. It behaves like the
``dict`` it replaces: ``store[pid] = (X_V, desc, kf_id)``, ``pop``, ``len``, iteration over the
ids oldest first.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[Any]
Retired = tuple[Array, NDArray[np.uint8], int]  # position in V (3,), descriptor (32,), kf id


class RetiredPoints:
    """Retired map points, oldest first; removed rows are marked and compacted away later."""

    def __init__(self) -> None:
        """Start empty."""
        self._row: dict[int, int] = {}  # point id -> row
        self._ids = np.zeros(0, np.int64)
        self._X = np.zeros((0, 3))
        self._desc = np.zeros((0, 32), np.uint8)
        self._kf = np.zeros(0, np.int64)
        self._alive = np.zeros(0, bool)
        self._used = 0  # rows written
        self._head = 0  # no live row before this one

    def __len__(self) -> int:
        """Return how many points are kept."""
        return len(self._row)

    def __bool__(self) -> bool:
        """Return whether any point is kept."""
        return bool(self._row)

    def __contains__(self, pid: object) -> bool:
        """Return whether point ``pid`` is kept."""
        return pid in self._row

    def __iter__(self) -> Iterator[int]:
        """Iterate over the point ids, oldest first."""
        return iter(self._row)

    def __getitem__(self, pid: int) -> Retired:
        """Return point ``pid``: (position (3,), descriptor (32,), keyframe id)."""
        r = self._row[pid]
        return self._X[r], self._desc[r], int(self._kf[r])

    def __setitem__(self, pid: int, value: Retired) -> None:
        """Retire point ``pid`` as the newest: ``value`` (position (3,), descriptor, kf id)."""
        if pid in self._row:
            self.pop(pid)
        if self._used == len(self._ids):
            self._grow()
        r = self._used
        self._used += 1
        self._ids[r], self._X[r], self._desc[r], self._kf[r] = pid, value[0], value[1], value[2]
        self._alive[r] = True
        self._row[pid] = r

    def pop(self, pid: int) -> Retired:
        """Remove point ``pid`` and return it (copies of its position and descriptor)."""
        r = self._row.pop(pid)
        self._alive[r] = False
        out = (self._X[r].copy(), self._desc[r].copy(), int(self._kf[r]))
        if 2 * len(self._row) < self._used - self._head and self._used > 64:
            self._compact()
        return out

    def pop_oldest(self) -> int:
        """Remove the oldest point; return its id."""
        while not self._alive[self._head]:
            self._head += 1
        pid = int(self._ids[self._head])
        self.pop(pid)
        return pid

    def clear(self) -> None:
        """Remove every point."""
        self.__init__()  # type: ignore[misc]

    def columns(self) -> tuple[NDArray[np.int64], Array, NDArray[np.int64]]:
        """Return every kept point, oldest first: ids (N,), positions (N, 3), keyframe ids (N,)."""
        rows = np.nonzero(self._alive[:self._used])[0]
        return self._ids[rows], self._X[rows], self._kf[rows]

    def descriptors(self, pids: NDArray[np.int64]) -> NDArray[np.uint8]:
        """Return the ORB rows (N, 32) uint8 of the kept points ``pids`` (N,)."""
        return self._desc[np.fromiter((self._row[int(p)] for p in pids), np.int64, len(pids))]

    def _grow(self) -> None:
        n = max(64, 2 * len(self._ids))
        self._ids = np.resize(self._ids, n)
        self._X = np.resize(self._X, (n, 3))
        self._desc = np.resize(self._desc, (n, 32))
        self._kf = np.resize(self._kf, n)
        alive = np.zeros(n, bool)
        alive[:self._used] = self._alive[:self._used]
        self._alive = alive

    def _compact(self) -> None:
        rows = np.nonzero(self._alive[:self._used])[0]
        self._ids, self._X = self._ids[rows], self._X[rows]
        self._desc, self._kf = self._desc[rows], self._kf[rows]
        self._alive = np.ones(len(rows), bool)
        self._used, self._head = len(rows), 0
        self._row = {int(p): r for r, p in enumerate(self._ids)}
