"""Paired timing for a loaded, shared machine: a path and its baseline called alternately, so that both see
the same moment's load; the figure is the median of the per-pair ratios. A short gap after each call lets
ONNX Runtime's spinning pool threads of one process go idle before the other process computes."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from bench.timing import Budget

GAP_S = 0.003


def time_paired(fn: Callable[[], object], base: Callable[[], object], budget: Budget, gap_s: float = GAP_S) -> dict[str, float]:
    """Alternate `base` and `fn` (bounded by the budget in pairs and seconds); medians and the median ratio fn/base."""
    for _ in range(budget.warmup):
        base(), fn()
    pairs: list[tuple[float, float]] = []
    deadline = time.perf_counter() + budget.seconds
    while len(pairs) < budget.iters and (len(pairs) < budget.min_iters or time.perf_counter() < deadline):
        t0 = time.perf_counter()
        base()
        t1 = time.perf_counter()
        time.sleep(gap_s)
        t2 = time.perf_counter()
        fn()
        t3 = time.perf_counter()
        time.sleep(gap_s)
        pairs.append((t1 - t0, t3 - t2))
    b, f = np.asarray(pairs).T * 1e3
    return {"paired_ratio": float(np.median(f / b)), "paired_ms": float(np.median(f)), "paired_base_ms": float(np.median(b)), "pairs": len(pairs)}
