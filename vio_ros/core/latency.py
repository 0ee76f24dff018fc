"""A latency histogram with fixed memory, for percentiles over hours of running."""

from __future__ import annotations

import math

import numpy as np


class LatencyHistogram:
    """
    Percentiles of every sample added, in O(1) memory.

    Geometric bins from ``lo_ms`` to ``hi_ms`` [ms] with ``rel_resolution`` relative width (1 %
    by default: a percentile is exact to 1 %); samples outside go to the end bins, and the exact
    maximum is kept.
    """

    def __init__(self, lo_ms: float = 0.01, hi_ms: float = 100_000.0,
                 rel_resolution: float = 0.01) -> None:
        if not (0.0 < lo_ms < hi_ms and rel_resolution > 0.0):
            raise ValueError("need 0 < lo_ms < hi_ms and rel_resolution > 0")
        self._lo = math.log(lo_ms)
        self._step = math.log1p(rel_resolution)
        n = math.ceil((math.log(hi_ms) - self._lo) / self._step) + 1
        self._counts = np.zeros(n, dtype=np.int64)
        self.count = 0
        self.max_ms = math.nan
        self._sum = 0.0

    def add(self, ms: float) -> None:
        """Add one latency sample [ms] (NaN is ignored)."""
        if not math.isfinite(ms):
            return
        k = 0 if ms <= 0.0 else int((math.log(ms) - self._lo) // self._step) + 1
        self._counts[min(max(k, 0), len(self._counts) - 1)] += 1
        self.count += 1
        self._sum += ms
        self.max_ms = ms if not self.max_ms >= ms else self.max_ms

    def percentile(self, q: float) -> float:
        """Return the ``q`` percentile [ms] (the upper edge of its bin), NaN when empty."""
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.count))
        k = int(np.searchsorted(np.cumsum(self._counts), rank))
        if k >= len(self._counts) - 1:  # the overflow bin: bounded by the maximum only
            return self.max_ms
        return min(math.exp(self._lo + k * self._step), self.max_ms)

    @property
    def mean_ms(self) -> float:
        """Mean of the samples [ms], NaN when empty."""
        return self._sum / self.count if self.count else math.nan
