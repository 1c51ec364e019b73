"""Late and missed samples: the same values drawn per cycle (a replay) as in one series (a
campaign), across blocks, within their stated distribution."""

from __future__ import annotations

import math

import numpy as np

from hil.sample_faults import BLOCK, SampleFaults


def test_per_cycle_draws_equal_the_series_across_block_boundaries():
    steps = 2 * BLOCK + 7
    series = SampleFaults(5, 17, 0.0004, 0.1)
    jitter, missed = series.jitter_series(steps), series.missed_series(steps)
    cycle = SampleFaults(5, 17, 0.0004, 0.1)
    assert jitter is not None and missed is not None and len(jitter) == steps
    assert [cycle.late(k) for k in range(steps)] == jitter.tolist()
    assert [cycle.missed(k) for k in range(steps)] == missed.tolist()


def test_the_draws_follow_their_distribution_and_their_stream():
    n = 20_000
    s = SampleFaults(0, 3, 0.00025, 0.1)
    jitter, missed = s.jitter_series(n), s.missed_series(n)
    assert jitter is not None and missed is not None
    assert jitter.min() >= 0.0 and jitter.max() < 0.00025
    assert abs(jitter.mean() - 0.000125) < 5 * 0.00025 / math.sqrt(12 * n)  # 5 sigma
    assert abs(missed.mean() - 0.1) < 5 * math.sqrt(0.1 * 0.9 / n)
    other = SampleFaults(0, 4, 0.00025, 0.1).jitter_series(n)
    assert other is not None and not np.array_equal(jitter, other)
    off = SampleFaults(0, 3, 0.0, 0.0)
    assert off.jitter_series(n) is None and off.missed_series(n) is None
    assert off.late(10) == 0.0 and off.missed(10) is False
