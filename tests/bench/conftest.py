"""Bench fixtures: the tiny wote preset exported once per session (cached under runs/bench/models)."""

from __future__ import annotations

import shutil

import pytest

from bench import graphs


@pytest.fixture(scope="session")
def tiny_wote() -> graphs.BenchModel:
    return graphs.prepare("wote", tiny=True)


@pytest.fixture(scope="session")
def needs_wrk() -> None:
    if shutil.which("wrk") is None:
        pytest.skip("wrk is not installed (apt-get install -y wrk, or make bench-deps)")
