"""Bounded timing loops and the statistics every benchmark reports."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Budget:
    """How long one measured cell may run: at most `iters` calls and `seconds` of wall time, after `warmup` calls."""

    iters: int = 200
    seconds: float = 5.0
    warmup: int = 3
    min_iters: int = 3  # a cell slower than its time budget still gets this many samples


def time_calls(fn: Callable[[], object], budget: Budget) -> np.ndarray:
    """Wall-clock seconds of each call of `fn`, bounded by the budget in count and time."""
    for _ in range(budget.warmup):
        fn()
    times: list[float] = []
    deadline = time.perf_counter() + budget.seconds
    while len(times) < budget.iters and (len(times) < budget.min_iters or time.perf_counter() < deadline):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.asarray(times)


def summarize(times_s: np.ndarray) -> dict[str, float]:
    """Median, p99 and mean in milliseconds, and the sample count."""
    ms = np.asarray(times_s) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "n": int(ms.size),
    }
