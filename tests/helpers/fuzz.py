"""Hypothesis settings the decoder fuzzers share: a fixed, fast run in `make test`, a full one in `make fuzz`."""

from __future__ import annotations

from hypothesis import HealthCheck, settings

FAST, FULL = 60, 500  # examples per property in `make test` / in the full run


def fuzz(n: int) -> settings:
    return settings(
        max_examples=n,
        deadline=None,
        database=None,
        derandomize=n == FAST,  # `make test`: the same cases every run
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
