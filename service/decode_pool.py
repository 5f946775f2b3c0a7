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


ALONE_INLINE_BYTES = 2 << 20  # a cheap body up to this decodes inline when it is the process's only request


class DecodePool:
    """Decodes a body of `threshold_bytes` or more in a worker thread, at most `concurrency` at a time; with
    `alone`, a body of up to ALONE_INLINE_BYTES that is cheap to decode (tensors as bytes: msgpack, a V2 binary
    body with a small JSON header) and the only request in the process decodes inline: the loop has nothing else
    to do, and the hop costs more than the decode (a view of the body's bytes)."""

    def __init__(self, threshold_bytes: int, concurrency: int, alone: Callable[[], bool] | None = None) -> None:
        self.threshold_bytes, self.alone = threshold_bytes, alone
        self._slots = asyncio.Semaphore(concurrency)

    async def run(
        self, nbytes: int, decode: Callable[..., T], *args: Any, lease: Lease | None = None, cheap: bool = False
    ) -> T:
        """`decode(*args)` for a body of `nbytes`; with the request's `lease`, its large region reads go off the
        loop too; `cheap`: the body's tensors are bytes to view, not numbers to parse."""
        inline = self._inline(nbytes, cheap)
        if lease is None:
            return await self._run(decode, *args, inline=inline)
        lease.loop_thread = threading.get_ident()
        try:
            return await self._run(decode, *args, inline=inline)
        except ReadOffLoop:
            lease.read_bytes = 0  # the inline run's small reads are done again, and counted again
            return await self._run(decode, *args, inline=False)
        finally:
            lease.loop_thread = None

    async def _run(self, decode: Callable[..., T], *args: Any, inline: bool) -> T:
        if inline:
            return decode(*args)
        async with self._slots:
            return await asyncio.to_thread(decode, *args)

    def _inline(self, nbytes: int, cheap: bool) -> bool:
        if nbytes < self.threshold_bytes:
            return True
        return cheap and nbytes <= ALONE_INLINE_BYTES and self.alone is not None and self.alone()
