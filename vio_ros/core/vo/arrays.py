"""
Small array helpers for the VO's hot paths.

:func:`unique_ints` is :func:`numpy.unique` for integer arrays by one sort. NumPy 2.3+ takes
a hash-based path for ``np.unique(a)`` without ``return_counts``, and on the VO's arrays (a few
hundred to a few thousand keyframe and point ids) it ran 0.4-0.5 ms a call against 0.05 ms by
sorting (2000 ids): three such calls per keyframe were 2 % of the VO's time on KITTI 06.
"""

from __future__ import annotations

from typing import Any, overload

import numpy as np
from numpy.typing import NDArray

Ints = NDArray[np.integer[Any]]


@overload
def unique_ints(a: Ints) -> Ints: ...


@overload
def unique_ints(a: Ints, return_counts: bool) -> Ints | tuple[Ints, Ints]: ...


def unique_ints(a: Ints, return_counts: bool = False) -> Ints | tuple[Ints, Ints]:
    """
    Return the sorted distinct values of the integer array ``a`` (N,), as ``np.unique`` does.

    With ``return_counts`` also how often each occurs (int64), as ``np.unique(a,
    return_counts=True)``. The same values and dtype as NumPy's, by one sort.
    """
    s = np.sort(np.asarray(a).ravel())
    first = np.empty(len(s), dtype=bool)
    if len(s):
        first[0] = True
        np.not_equal(s[1:], s[:-1], out=first[1:])
    values = s[first]
    if not return_counts:
        return values
    starts = np.flatnonzero(first)
    return values, np.diff(np.append(starts, len(s))).astype(np.int64)
