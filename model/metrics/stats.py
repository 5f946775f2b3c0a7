"""Intervals for the report's headline figures: the percentile bootstrap over scenes, paired when a figure
compares selections (the same resampled scenes for both), so a comparison's interval carries its pairing."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

RESAMPLES = 2000
LEVEL = 0.95
SEED = 0


def bootstrap(
    stat: Callable[..., float], *columns: np.ndarray, resamples: int = RESAMPLES, seed: int = SEED
) -> dict[str, float]:
    """{"value", "lo", "hi"}: `stat` of the per-scene columns (equal lengths) and its 95% percentile interval
    over `resamples` draws of the scenes with replacement (the same draw for every column)."""
    cols = [np.asarray(c, dtype=np.float64) for c in columns]
    n = len(cols[0])
    if any(len(c) != n for c in cols):
        raise ValueError(f"columns of unequal length: {[len(c) for c in cols]}")
    idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    draws = np.array([stat(*(c[i] for c in cols)) for i in idx])
    lo, hi = np.nanpercentile(draws, [50 * (1 - LEVEL), 50 * (1 + LEVEL)])
    return {"value": float(stat(*cols)), "lo": float(lo), "hi": float(hi)}


def mean_interval(values: np.ndarray) -> dict[str, float]:
    """The mean over scenes with its interval."""
    return bootstrap(np.mean, values)


def ratio_interval(num: np.ndarray, den: np.ndarray) -> dict[str, float]:
    """mean(num) / mean(den) over the same scenes, with its paired interval (nan where mean(den) is 0)."""
    return bootstrap(lambda a, b: a.mean() / b.mean() if b.mean() else np.nan, num, den)


def apart(a: dict[str, float], b: dict[str, float]) -> bool:
    """True when interval a lies wholly above interval b."""
    return a["lo"] > b["hi"]


def fmt(x: dict[str, float], digits: int = 3) -> str:
    """'value [lo, hi]'."""
    return f"{x['value']:.{digits}f} [{x['lo']:.{digits}f}, {x['hi']:.{digits}f}]"
