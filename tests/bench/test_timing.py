"""The timing loop stays inside its budget in count and time."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bench.timing import Budget, summarize, time_calls


def test_time_calls_stops_at_its_count():
    calls = []
    times = time_calls(lambda: calls.append(1), Budget(iters=7, seconds=10.0, warmup=2))
    assert len(times) == 7 and len(calls) == 9


def test_time_calls_stops_at_its_time_but_keeps_min_iters():
    t0 = time.perf_counter()
    times = time_calls(lambda: time.sleep(0.02), Budget(iters=10_000, seconds=0.1, warmup=0, min_iters=3))
    assert 3 <= len(times) <= 8 and time.perf_counter() - t0 < 1.0
    assert np.all(times >= 0.02)


def test_summarize_matches_hand_percentiles():
    s = summarize(np.arange(1, 101) / 1e3)  # 1..100 ms
    # median of 1..100 is 50.5; p99 by linear interpolation sits at rank 0.99 * 99 = 98.01 -> 99.01 ms
    assert s["median_ms"] == pytest.approx(50.5) and s["p99_ms"] == pytest.approx(99.01) and s["n"] == 100
