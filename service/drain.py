"""Graceful drain: on SIGTERM stop taking connections, answer every request already begun, then exit 0.

A request is in flight from its first byte. `counting_protocol(base)` extends uvicorn's HTTP protocol so that a
connection knows when bytes of a request arrived that no finished response has answered yet (headers still
coming, a body uploading, the app running): `busy_connections` counts uploads the ASGI app has not been called
for yet, and each request's scope carries the moment of its first byte. `DrainGate` (ASGI middleware) lets the
requests begun before the drain through, answers those begun after it 503 + `Connection: close` (a kept-alive
client reconnects to another replica), and answers 503 to a request still running when the drain's deadline
cancels it. `service.cli` drives the drain; gRPC counts its calls in `Drain.inflight` too.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from service.asgi import ASGIApp, Message, Receive, Scope, Send, send_error
from service.errors import ApiError

LIVE_PATH = "/v2/health/live"  # liveness stays 200 while draining: the process is alive, just leaving
FIRST_BYTE = "plans.first_byte_s"  # scope key: time.monotonic() when the request's first byte arrived
REFUSAL = "server: draining for shutdown; retry (another replica will answer)"
CUT = "server: shutting down, and this request did not finish within PLANS_DRAIN_TIMEOUT_S; retry"


@dataclass
class Drain:
    """Whether the server is draining, since when, and how many requests are inside the app."""

    draining: bool = False
    since: float = math.inf  # time.monotonic() of the SIGTERM
    inflight: int = 0

    @property
    def idle(self) -> bool:
        """No request inside the app (HTTP ones may still be uploading: see busy_connections)."""
        return self.inflight == 0

    def begin(self) -> None:
        self.draining, self.since = True, min(self.since, time.monotonic())

    def admits(self, scope: Scope) -> bool:
        """Not draining, or the request's first byte came before the drain began (liveness always). Set by hand,
        `draining` alone refuses everything."""
        return not self.draining or scope.get(FIRST_BYTE, math.inf) < self.since or scope.get("path") == LIVE_PATH


class CountingProtocol:
    """Mixed into uvicorn's h11 or httptools protocol (both keep the request in `self.cycle`)."""

    cycle: Any
    partial = False  # bytes of a request whose headers are not complete yet
    first_byte_s = 0.0

    @property
    def busy(self) -> bool:
        """Some request on this connection has begun and is not done (response sent, body all read)."""
        return self.partial or not done(self.cycle)

    def data_received(self, data: bytes) -> None:
        before = self.cycle
        if data and not self.busy:
            self.first_byte_s = time.monotonic()  # the first byte of a new request
        super().data_received(data)  # type: ignore[misc]
        if self.cycle is not before and self.cycle is not None:  # its headers completed: the app takes it from here
            self.cycle.scope[FIRST_BYTE] = self.first_byte_s
        self.partial = bool(data) and done(self.cycle) and (self.partial or self.cycle is before)


def done(cycle: Any) -> bool:
    """Whether the request of a protocol's cycle (None: none yet) has its response and no body left to come."""
    return cycle is None or (cycle.response_complete and not cycle.more_body)


def counting_protocol(base: type) -> type:
    """uvicorn's HTTP protocol class `base`, counting requests from their first byte."""
    return type(f"Counting{base.__name__}", (CountingProtocol, base), {})


def busy_connections(connections: Iterable[object]) -> int:
    return sum(1 for c in connections if getattr(c, "busy", False))


class DrainGate:
    """ASGI middleware: admits and counts requests; refuses those begun after the drain; answers cut ones 503."""

    def __init__(self, app: ASGIApp, drain: Drain) -> None:
        self.app, self.drain = app, drain

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if not self.drain.admits(scope):
            await refuse(send, REFUSAL)
            return
        started = False

        async def tracked(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        self.drain.inflight += 1
        try:
            await self.app(scope, receive, tracked)
        except asyncio.CancelledError:  # the drain's deadline passed: answer it rather than drop it
            if started:
                raise
            await refuse(send, CUT)  # and return: the task has done what it can; uvicorn need not log it
        finally:
            self.drain.inflight -= 1


async def refuse(send: Send, message: str) -> None:
    """503 with Retry-After, closing the connection so that a keep-alive client reconnects elsewhere."""
    await send_error(send, ApiError(503, message, {"Retry-After": "1", "Connection": "close"}))
