"""Paired timing alternates the two calls, stays within its budget and reports the ratio of their own durations."""
from __future__ import annotations

import time

from bench.paired import time_paired
from bench.timing import Budget


def test_alternates_within_budget_and_ratio_follows_the_slower_call():
    order: list[str] = []

    def base() -> None:
        order.append("b")
        time.sleep(0.001)

    def fn() -> None:
        order.append("f")
        time.sleep(0.006)

    out = time_paired(fn, base, Budget(iters=12, seconds=5.0, warmup=1), gap_s=0.0)
    assert out["pairs"] == 12 and order == ["b", "f"] * 13
    assert out["paired_ms"] >= 6.0 and out["paired_base_ms"] >= 1.0 and out["paired_ratio"] > 1.0
