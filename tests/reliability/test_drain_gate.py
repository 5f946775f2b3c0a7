"""The drain's pieces on their own: DrainGate (plain ASGI) and the connection that counts from the first byte."""

from __future__ import annotations

import asyncio
import math

from service.drain import FIRST_BYTE, LIVE_PATH, Drain, DrainGate, busy_connections, counting_protocol


def call(gate: DrainGate, path: str, first_byte_s: float | None = None) -> list[dict]:
    """Run one HTTP request through the gate; the messages it sent."""
    sent: list[dict] = []

    async def receive() -> dict:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict) -> None:
        sent.append(message)

    scope = {"type": "http", "path": path, "method": "GET"} | ({FIRST_BYTE: first_byte_s} if first_byte_s else {})
    asyncio.run(gate(scope, receive, send))
    return sent


def test_gate_admits_what_began_before_the_drain_and_refuses_what_began_after():
    drain, seen = Drain(), []

    async def app(scope, receive, send):
        seen.append(drain.inflight)  # the request is counted while the app runs
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    gate = DrainGate(app, drain)
    assert call(gate, "/v1/models")[0]["status"] == 200 and seen == [1] and drain.inflight == 0
    drain.begin()
    refused = call(gate, "/v1/models/wote/predict", first_byte_s=drain.since + 1e-3)
    headers = dict(refused[0]["headers"])
    assert refused[0]["status"] == 503 and headers[b"retry-after"] == b"1" and headers[b"connection"] == b"close"
    assert b"draining" in refused[1]["body"] and seen == [1]  # the app never saw it
    assert call(gate, "/v1/models", first_byte_s=drain.since - 1e-3)[0]["status"] == 200 and seen == [1, 1]
    assert call(gate, "/v1/models")[0]["status"] == 503  # no first-byte time (another server): refused
    assert call(gate, LIVE_PATH)[0]["status"] == 200 and seen == [1, 1, 1]


def test_gate_answers_503_for_a_request_cancelled_before_its_response():
    async def app(scope, receive, send):
        await asyncio.sleep(math.inf)  # the drain's deadline cancels it

    sent: list[dict] = []

    async def send(message: dict) -> None:
        sent.append(message)

    async def main() -> None:
        task = asyncio.ensure_future(DrainGate(app, Drain())({"type": "http", "path": "/x"}, None, send))
        await asyncio.sleep(0.01)
        task.cancel()
        await task  # it answered, and so ends without raising

    asyncio.run(main())
    assert sent[0]["status"] == 503 and b"PLANS_DRAIN_TIMEOUT_S" in sent[1]["body"]


class Cycle:
    def __init__(self) -> None:
        self.scope: dict = {}
        self.response_complete = False
        self.more_body = True


class FakeProtocol:
    """The part of uvicorn's protocol the counting sees: `cycle`, made when the headers are complete."""

    def __init__(self) -> None:
        self.cycle: Cycle | None = None

    def data_received(self, data: bytes) -> None:
        self.buffer = getattr(self, "buffer", b"") + data
        if b"\r\n\r\n" in self.buffer:
            self.cycle, self.buffer = Cycle(), b""


def test_a_connection_is_busy_from_the_first_byte_until_its_response_and_body_are_done():
    conn = counting_protocol(FakeProtocol)()
    assert not conn.busy
    conn.data_received(b"POST /x HT")  # no headers yet: the app has not seen it, but it has begun
    assert conn.busy and busy_connections([conn, counting_protocol(FakeProtocol)()]) == 1
    began = conn.first_byte_s
    conn.data_received(b"TP/1.1\r\n\r\n")
    assert conn.busy and conn.cycle.scope[FIRST_BYTE] == began  # stamped with its first byte, not its last
    conn.cycle.response_complete = True  # answered early (say 413) while the body still comes: still busy
    conn.data_received(b"more body")
    assert conn.busy
    conn.cycle.more_body = False
    assert not conn.busy
