"""Graceful drain: after SIGTERM, new requests get 503 + Retry-After while the admitted ones finish.

`DrainGate` is plain ASGI middleware that counts the HTTP requests in flight and, once `Drain.draining`
is set, refuses new ones; `service.cli` sets it on SIGTERM and exits once nothing is in flight.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

LIVE_PATH = "/v2/health/live"  # liveness stays 200 while draining: the process is alive, just leaving
REFUSAL = json.dumps({"error": "server: draining for shutdown; retry (another replica will answer)"}).encode()

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]


@dataclass
class Drain:
    """Whether the server is draining, and how many admitted HTTP requests are still in flight."""

    draining: bool = False
    inflight: int = 0

    @property
    def idle(self) -> bool:
        return self.inflight == 0


class DrainGate:
    """ASGI middleware: admits and counts requests, or answers 503 once draining (liveness excepted)."""

    def __init__(self, app: Callable[[Scope, Receive, Send], Awaitable[None]], drain: Drain) -> None:
        self.app, self.drain = app, drain

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.drain.draining and scope.get("path") != LIVE_PATH:
            await refuse(send)
            return
        self.drain.inflight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.drain.inflight -= 1


async def refuse(send: Send) -> None:
    """503 with Retry-After, closing the connection so that a keep-alive client reconnects elsewhere."""
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(REFUSAL)).encode()),
               (b"retry-after", b"1"), (b"connection", b"close")]
    await send({"type": "http.response.start", "status": 503, "headers": headers})
    await send({"type": "http.response.body", "body": REFUSAL})
