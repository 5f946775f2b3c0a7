"""The admission middleware driven directly over ASGI (the hostile-input table, issue 14), where "nothing was
read" can be checked exactly: byte budget, chunked bodies, request limit, full queue, a stalled chunk.

The same rows over the wire, against a real `plans-serve`: test_hostile.py.
"""

from __future__ import annotations

import asyncio
import time

from service.admission import Admission, Budget

PREDICT = "/v1/models/wote/predict"


# -- admission, driven over ASGI ---------------------------------------------------------------------------
class App:
    """A stand-in app that reads the whole body (recording each chunk) unless told to wait on an event first."""

    def __init__(self) -> None:
        self.calls, self.chunks, self.gate = 0, [], asyncio.Event()

    async def __call__(self, scope, receive, send) -> None:
        self.calls += 1
        if scope["path"] == "/hold":
            await self.gate.wait()
        more = True
        while more:
            message = await receive()
            self.chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})


def http_scope(path: str = PREDICT, length: int | None = None) -> dict:
    headers = [] if length is None else [(b"content-length", str(length).encode())]
    return {"type": "http", "path": path, "method": "POST", "headers": headers}


class Client:
    """One ASGI request: its body chunks (or a stall), what was sent back, and how many chunks were pulled."""

    def __init__(self, chunks: list[bytes], stall: bool = False) -> None:
        self.chunks, self.stall, self.pulled, self.sent = list(chunks), stall, 0, []

    async def receive(self) -> dict:
        if not self.chunks:
            if self.stall:
                await asyncio.Event().wait()  # never set: the client sends nothing more
            return {"type": "http.disconnect"}
        self.pulled += 1
        chunk = self.chunks.pop(0)
        return {"type": "http.request", "body": chunk, "more_body": bool(self.chunks) or self.stall}

    async def send(self, message: dict) -> None:
        self.sent.append(message)

    @property
    def status(self) -> int:
        return self.sent[0]["status"]

    def header(self, name: bytes) -> bytes | None:
        return dict(self.sent[0]["headers"]).get(name)


def admission(app, max_requests: int = 4, max_bytes: int = 1000, timeout_s: float = 5.0, full: tuple = ()) -> Admission:
    return Admission(
        app,
        budget=Budget(max_requests, max_bytes),
        body_timeout_s=timeout_s,
        max_body_bytes=800,
        queue_full=lambda model: model in full,
    )


def test_asgi_over_the_byte_budget_is_503_with_nothing_read():
    async def main():
        app = App()
        mw = admission(app)
        first = Client([b"x" * 600])
        hold = asyncio.create_task(mw(http_scope("/hold", 600), first.receive, first.send))
        await asyncio.sleep(0)
        second = Client([b"y" * 500])
        await mw(http_scope(length=500), second.receive, second.send)  # 600 + 500 > 1000
        assert second.status == 503 and second.header(b"retry-after") == b"1"
        assert second.header(b"connection") == b"close"
        assert second.pulled == 0 and app.calls == 1  # refused from the headers: no chunk read, no app
        app.gate.set()
        await hold
        third = Client([b"z" * 500])
        await mw(http_scope(length=500), third.receive, third.send)  # the first one's bytes were given back
        assert third.status == 200 and mw.budget.bytes == 0 and mw.budget.requests == 0

    asyncio.run(main())


def test_asgi_chunked_body_is_counted_as_it_arrives():
    async def main():
        mw = admission(App())
        client = Client([b"a" * 400, b"b" * 400, b"c" * 400])  # no Content-Length: 1200 > 1000 on the third chunk
        await mw(http_scope(), client.receive, client.send)
        assert client.status == 503 and client.pulled == 3 and b"PLANS_MAX_INFLIGHT_BYTES" in client.sent[1]["body"]
        assert mw.budget.bytes == 0

    asyncio.run(main())


def test_asgi_request_limit_and_full_queue_are_503_and_probes_always_pass():
    async def main():
        app = App()
        mw = admission(app, max_requests=1, full=("resworld",))
        held = Client([b"x"])
        hold = asyncio.create_task(mw(http_scope("/hold", 1), held.receive, held.send))
        await asyncio.sleep(0)
        over, probe = Client([b""]), Client([b""])
        await mw(http_scope(length=0), over.receive, over.send)
        await mw(http_scope("/v2/health/ready", 0), probe.receive, probe.send)
        assert over.status == 503 and b"PLANS_MAX_CONNECTIONS" in over.sent[1]["body"] and probe.status == 200
        app.gate.set()
        await hold
        for path in (
            "/v2/models/resworld/infer",
            "/v2/models/resworld/versions/1/infer",
            "/v1/models/resworld/predict",
        ):
            queued = Client([b"x"])
            await mw(http_scope(path, 1), queued.receive, queued.send)
            assert queued.status == 503 and b"PLANS_QUEUE_LIMIT" in queued.sent[1]["body"] and queued.pulled == 0, path
        for path in ("/v2/models/wote/versions/1/infer", "/v1/models/resworld/versions/1/predict"):
            other = Client([b"x"])  # another model's queue, or no such route (FastAPI's 404): not shed here
            await mw(http_scope(path, 1), other.receive, other.send)
            assert other.status == 200, path
        app.gate.clear()
        held_again = Client([b"x"])
        hold = asyncio.create_task(mw(http_scope("/hold", 1), held_again.receive, held_again.send))
        await asyncio.sleep(0)
        refused, versioned_probe = Client([b""]), Client([b""])  # the request limit is reached again
        await mw(http_scope("/v2/models/wote/versions/1/config", 0), refused.receive, refused.send)
        await mw(http_scope("/v2/models/wote/versions/1/ready", 0), versioned_probe.receive, versioned_probe.send)
        assert refused.status == 503 and versioned_probe.status == 200
        app.gate.set()
        await hold

    asyncio.run(main())


def test_asgi_stalled_chunk_is_408_with_connection_close():
    async def main():
        mw = admission(App(), timeout_s=0.05)
        client = Client([b"x" * 10], stall=True)
        start = time.perf_counter()
        await mw(http_scope(length=100), client.receive, client.send)
        waited = time.perf_counter() - start
        assert client.status == 408 and client.header(b"connection") == b"close" and 0.05 <= waited < 1.0
        assert mw.budget.bytes == 0 and mw.budget.requests == 0

    asyncio.run(main())
