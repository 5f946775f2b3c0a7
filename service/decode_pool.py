"""`DecodePool`: where a request body is decoded, on the event loop (small bodies) or in a worker thread.

The event loop keeps serving (probes included) while a large body is parsed; a semaphore bounds how many large
bodies are expanded into arrays at once. Small bodies decode inline: a thread hop costs more than they do. A decode
running inline that reaches a large shared-memory read (`service.shm.ReadOffLoop`) starts again in a thread, so the
copy out of a region (page faults on a fresh buffer, 100 ms and more for 64 MiB on a busy host) never stalls the
loop: nothing was read when it stops, and what it leased stays leased for the second run.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import Any, TypeVar

from service.shm import Lease, ReadOffLoop

T = TypeVar("T")


class DecodePool:
    """Decodes a body of `threshold_bytes` or more in a worker thread, at most `concurrency` at a time."""

    def __init__(self, threshold_bytes: int, concurrency: int) -> None:
        self.threshold_bytes = threshold_bytes
        self._slots = asyncio.Semaphore(concurrency)

    async def run(self, nbytes: int, decode: Callable[..., T], *args: Any, lease: Lease | None = None) -> T:
        """`decode(*args)` for a body of `nbytes`; with the request's `lease`, its large region reads go off the
        loop too."""
        if lease is None:
            return await self._run(nbytes, decode, *args)
        lease.loop_thread = threading.get_ident()
        try:
            return await self._run(nbytes, decode, *args)
        except ReadOffLoop:
            lease.read_bytes = 0  # the inline run's small reads are done again, and counted again
            return await self._run(max(nbytes, self.threshold_bytes), decode, *args)
        finally:
            lease.loop_thread = None

    async def _run(self, nbytes: int, decode: Callable[..., T], *args: Any) -> T:
        if nbytes < self.threshold_bytes:
            return decode(*args)
        async with self._slots:
            return await asyncio.to_thread(decode, *args)
