"""Engine calls held on demand, so that a request stays in flight as long as a test likes."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from service import batching
from service.engine import Engine


@contextmanager
def held_engine(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[threading.Event, threading.Event]]:
    """Every engine call sets `entered`, then waits for `release` (30 s at most); leaving the block releases all."""
    entered, release, original = threading.Event(), threading.Event(), Engine.run

    def run(self, feeds, outputs=None, wide=False):
        entered.set()
        release.wait(timeout=30)
        return original(self, feeds, outputs, wide)

    monkeypatch.setattr(Engine, "run", run)
    monkeypatch.setattr(batching, "INLINE_MAX_S", -1.0)  # a held call is a slow one: never run on the event loop
    try:
        yield entered, release
    finally:
        release.set()
