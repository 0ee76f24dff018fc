"""The node's latency histogram: percentiles of every sample in fixed memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vio_ros.core.latency import LatencyHistogram


def test_percentiles_match_numpy_to_one_percent() -> None:
    rng = np.random.default_rng(0)
    x = rng.lognormal(2.0, 1.0, 20_000)
    h = LatencyHistogram()
    for v in x:
        h.add(float(v))
    assert h.count == len(x) and h.max_ms == x.max()
    for q in (1, 50, 95, 99, 99.9):
        assert h.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.011)
    assert h.percentile(100) == x.max() and h.mean_ms == pytest.approx(x.mean())


def test_empty_out_of_range_and_bad_values() -> None:
    h = LatencyHistogram(lo_ms=1.0, hi_ms=100.0)
    assert math.isnan(h.percentile(50)) and math.isnan(h.mean_ms)
    h.add(math.nan)
    assert h.count == 0
    for v in (0.0, 0.5, 5000.0):
        h.add(v)
    assert h.count == 3 and h.percentile(1) == 1.0 and h.max_ms == 5000.0
    assert h.percentile(100) == 5000.0
    with pytest.raises(ValueError):
        LatencyHistogram(lo_ms=2.0, hi_ms=1.0)
