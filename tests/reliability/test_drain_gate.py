"""DrainGate on its own (plain ASGI): counts what is in flight, refuses new requests while draining, not liveness."""
from __future__ import annotations

import asyncio

from service.drain import LIVE_PATH, Drain, DrainGate


def call(gate: DrainGate, path: str) -> list[dict]:
    """Run one HTTP request through the gate; the messages it sent."""
    sent: list[dict] = []

    async def receive() -> dict:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict) -> None:
        sent.append(message)

    asyncio.run(gate({"type": "http", "path": path, "method": "GET"}, receive, send))
    return sent


def test_gate_counts_in_flight_and_refuses_while_draining():
    drain, seen = Drain(), []

    async def app(scope, receive, send):
        seen.append(drain.inflight)  # the request is counted while the app runs
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    gate = DrainGate(app, drain)
    assert call(gate, "/v1/models")[0]["status"] == 200 and seen == [1] and drain.idle
    drain.draining = True
    refused = call(gate, "/v1/models/wote/predict")
    headers = dict(refused[0]["headers"])
    assert refused[0]["status"] == 503 and headers[b"retry-after"] == b"1" and headers[b"connection"] == b"close"
    assert b"draining" in refused[1]["body"] and seen == [1]  # the app never saw it
    assert call(gate, LIVE_PATH)[0]["status"] == 200 and seen == [1, 1]
