"""Engine calls held on demand, so that a request stays in flight as long as a test likes."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from service.engine import Engine


@contextmanager
def held_engine(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[threading.Event, threading.Event]]:
    """Every engine call sets `entered`, then waits for `release` (30 s at most); leaving the block releases all."""
    entered, release, original = threading.Event(), threading.Event(), Engine.run

    def run(self, feeds, outputs=None):
        entered.set()
        release.wait(timeout=30)
        return original(self, feeds, outputs)

    monkeypatch.setattr(Engine, "run", run)
    try:
        yield entered, release
    finally:
        release.set()
