"""Admission control before any body byte is read, and deadlines on what a client sends.

`Admission` is plain ASGI middleware around the whole app. From the request line and headers alone it
refuses (503 + `Retry-After`, `Connection: close`, nothing read) a request that would take the server past
its concurrent-request limit, past its budget of body bytes in flight (declared `Content-Length`; a chunked
body is counted as it arrives) or onto a model queue that is already full. It then bounds the wait for each
body chunk: a stalled upload ends with 408 and the connection is closed. Health and readiness probes are
never refused or counted, nor is `/metrics`: they are the reserved budget that a flood of requests cannot take.
What uvicorn handles outside ASGI (a request's line and headers, an answer's bytes once handed to it) is bounded
by service/http_protocol.py; an admitted request carries its budget in its scope (`BUDGET_KEY`), so that its
unsent answer counts against it.
"""

from __future__ import annotations

import asyncio
import re
from collections.abc import Callable
from dataclasses import dataclass

from service.asgi import ASGIApp, Message, Receive, Scope, Send, send_error
from service.errors import ApiError

# never refused or counted (a model's readiness with or without Triton's version segment)
PROBES = re.compile(r"^/v2/health/(live|ready)$|^/v2/models/[^/]+/(versions/[^/]*/)?ready$|^/metrics$")
# routes that queue work: v1 predict and render, V2 infer with or without the version segment
INFERENCE = re.compile(
    r"^/v1/models/(?P<model>[^/]+)/(predict|render)$|^/v2/models/(?P<v2>[^/]+)/(versions/[^/]*/)?infer$"
)
BUDGET_KEY = "plans.budget"  # scope key: the Budget that admitted the request (its unsent answer counts there)
CLOSE = {"Connection": "close"}  # the rest of a refused or stalled body is never read: the connection goes


@dataclass
class Budget:
    """What is admitted now: requests, the body bytes they declared (or sent) and the bytes of answers still
    waiting for their clients (service/http_protocol.py), against their limits."""

    max_requests: int
    max_bytes: int
    requests: int = 0
    bytes: int = 0

    def refusal(self, nbytes: int) -> str | None:
        """Why a request declaring `nbytes` cannot be admitted now, or None."""
        if self.requests >= self.max_requests:
            return f"server: {self.requests} requests in flight, the limit (PLANS_MAX_CONNECTIONS); retry shortly"
        if self.bytes + nbytes > self.max_bytes:
            return (
                f"server: {self.bytes} bytes of bodies and unsent answers in flight and this request declares "
                f"{nbytes}, over PLANS_MAX_INFLIGHT_BYTES={self.max_bytes}; retry shortly"
            )
        return None


class Admission:
    """ASGI middleware: admit or refuse each request from its headers, then time-limit its body chunks."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        budget: Budget,
        body_timeout_s: float,
        max_body_bytes: int,
        queue_full: Callable[[str], bool],
    ) -> None:
        self.app, self.budget, self.body_timeout_s = app, budget, body_timeout_s
        self.max_body_bytes, self.queue_full = max_body_bytes, queue_full

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or PROBES.match(scope["path"]):
            await self.app(scope, receive, send)
            return
        reserved = min(declared_length(scope), self.max_body_bytes)  # the routes never read past the body limit
        refusal = self.budget.refusal(reserved) or self._queue_refusal(scope["path"])
        if refusal is not None:
            await send_error(send, ApiError(503, refusal, {"Retry-After": "1", **CLOSE}))
            return
        self.budget.requests += 1
        self.budget.bytes += reserved
        scope[BUDGET_KEY] = self.budget
        body = BodyReader(receive, self.budget, reserved, self.body_timeout_s)
        started = False

        async def send_started(message: Message) -> None:
            nonlocal started
            started = True
            await send(message)

        try:
            await self.app(scope, body.receive, send_started)
        except ApiError as exc:  # raised by the body reader where no route turned it into an answer
            if started:
                raise
            await send_error(send, exc)
        finally:
            self.budget.requests -= 1
            self.budget.bytes -= body.held

    def _queue_refusal(self, path: str) -> str | None:
        match = INFERENCE.match(path)
        model = None if match is None else match["model"] or match["v2"]
        if model is not None and self.queue_full(model):
            return f"model: the {model} queue is full (PLANS_QUEUE_LIMIT); retry shortly"
        return None


class BodyReader:
    """The request's `receive`: each body chunk within `timeout_s` (else 408), bytes past the reservation counted."""

    def __init__(self, receive: Receive, budget: Budget, reserved: int, timeout_s: float) -> None:
        self._receive, self.budget, self.timeout_s = receive, budget, timeout_s
        self.held, self.received, self.done = reserved, 0, False

    async def receive(self) -> Message:
        if self.done:  # the body is in: what remains is waiting for a disconnect, which has no deadline
            return await self._receive()
        try:
            async with asyncio.timeout(self.timeout_s):
                message = await self._receive()
        except TimeoutError:
            self.done = True
            reason = f"body: no data for {self.timeout_s:g} s (PLANS_BODY_TIMEOUT_S); closing the connection"
            raise ApiError(408, reason, CLOSE) from None
        if message["type"] != "http.request":
            self.done = True
            return message
        self.received += len(message.get("body", b""))
        self.done = not message.get("more_body", False)
        self._count_past_reservation()
        return message

    def _count_past_reservation(self) -> None:
        """A chunked body (or one longer than declared) is counted against the budget as it arrives."""
        extra = self.received - self.held
        if extra <= 0:
            return
        self.held += extra
        self.budget.bytes += extra
        if self.budget.bytes > self.budget.max_bytes:
            self.done = True
            raise ApiError(
                503,
                f"body: {self.budget.bytes} body bytes in flight, over PLANS_MAX_INFLIGHT_BYTES="
                f"{self.budget.max_bytes}; retry shortly",
                {"Retry-After": "1", **CLOSE},
            )


def declared_length(scope: Scope) -> int:
    """The request's Content-Length, 0 when absent (chunked bodies are counted as they arrive)."""
    for name, value in scope["headers"]:
        if name == b"content-length":
            return int(value) if value.isdigit() else 0  # uvicorn's parser refuses a malformed length itself
    return 0
