"""ModelInfer under the HTTP admission budget (`service.admission.Budget`): requests and body bytes in flight.

gRPC hands a unary handler its message only once it is read whole, and a message names no size before it is
read. So ModelInfer is served as a stream-unary method (the same on the wire to a unary client), which lets the
call be admitted before its message is read: one more request must fit the budget's request limit, and reading
reserves room for the largest message (PLANS_MAX_BODY_BYTES, gRPC's max_receive_message_length too) in the
shared byte budget; once the message is in, the reservation shrinks to its size, held until the call ends. At most
READ_SLOTS messages are read at once: a burst of calls waits for a slot (a read on loopback takes milliseconds)
instead of reserving the largest message many times over, and HTTP keeps the rest of the budget.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

from service.admission import Budget
from service.errors import ApiError, overloaded

READ_SLOTS = 2  # messages read at once; each holds PLANS_MAX_BODY_BYTES of the budget while it is read


class Intake:
    """Reads each call's one message within `budget`, `max_bytes` reserved per read, each read within `timeout_s`."""

    def __init__(self, budget: Budget, max_bytes: int, timeout_s: float) -> None:
        self.budget, self.max_bytes, self.timeout_s = budget, max_bytes, timeout_s
        # no more reads at once than the budget has room for: one read never refuses another merely by reserving
        self._slots = asyncio.Semaphore(max(1, min(READ_SLOTS, budget.max_bytes // max_bytes)))

    @asynccontextmanager
    async def message(self, read: Callable[[], Awaitable[bytes]]) -> AsyncIterator[bytes]:
        """The message `read` returns, counted in the budget until the block ends. UNAVAILABLE (503) when the
        budget has no room for one more request or for reading the largest message, DEADLINE_EXCEEDED (408) when
        the message does not arrive within `timeout_s` (PLANS_BODY_TIMEOUT_S)."""
        refusal = self.budget.refusal(0)
        if refusal is not None:  # the request limit: refused at once, nothing read
            raise overloaded(refusal)
        body = await self._read(read)
        try:
            yield body
        finally:
            self.budget.requests -= 1
            self.budget.bytes -= len(body)

    async def _read(self, read: Callable[[], Awaitable[bytes]]) -> bytes:
        """Wait for a read slot, reserve the largest message, read; the reservation shrinks to what came."""
        try:
            async with asyncio.timeout(self.timeout_s):
                await self._slots.acquire()
        except TimeoutError:
            raise overloaded(f"server: no gRPC read slot within {self.timeout_s:g} s (PLANS_BODY_TIMEOUT_S)") from None
        try:
            refusal = self.budget.refusal(self.max_bytes)  # HTTP's check, for a message of the largest size
            if refusal is not None:
                raise overloaded(f"{refusal} (a gRPC message is read into room for PLANS_MAX_BODY_BYTES)")
            self.budget.requests += 1
            self.budget.bytes += self.max_bytes
            try:
                async with asyncio.timeout(self.timeout_s):
                    body = await read()
            except BaseException as exc:
                self.budget.requests -= 1
                self.budget.bytes -= self.max_bytes
                if isinstance(exc, TimeoutError):
                    raise ApiError(
                        408, f"body: the message did not arrive within {self.timeout_s:g} s (PLANS_BODY_TIMEOUT_S)"
                    ) from None
                raise
            self.budget.bytes -= self.max_bytes - len(body)
            return body
        finally:
            self._slots.release()
