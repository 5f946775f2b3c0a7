"""Lean ASGI endpoints for inference: v1 predict, v1 render and V2 infer answered without FastAPI.

`FastPath` sits inside the app's whole-app middlewares (drain, admission) and in front of FastAPI. It matches
the three inference paths (POST only) and runs them straight: token check, model lookup, one body buffer,
decode, infer, encode, send. Everything else (ops routes, OpenAPI, docs, other methods) goes on to FastAPI,
which still declares the three routes so that its OpenAPI document describes them.

A client that goes away is noticed while its body arrives (the server's receive says `http.disconnect`) and,
once the body is in, by one task per request that waits on receive for that message and then cancels the
request's work: either way the request is counted as 499 (`Runtime.track`), logged in one line, and answered
nothing.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass
from typing import Any

import orjson
from starlette.requests import Request
from starlette.responses import Response

from service.codec import body_too_large
from service.deps import check_token
from service.errors import ApiError, Disconnected
from service.kserve import ascii_count
from service.model_api import Hold
from service.runtime import Outcome, Runtime, Served

log = logging.getLogger("plans.fastpath")

Scope = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


@dataclass(frozen=True)
class Reply:
    """A successful response: body, media type and extra headers (Server-Timing is added by the pipeline)."""

    content: bytes
    media_type: str
    headers: dict[str, str]


@dataclass
class Call:
    """One inference request as a handler sees it."""

    runtime: Runtime
    served: Served
    model: str
    headers: dict[str, str]  # lower-case names
    hold: Hold  # the request's shared-memory lease (`hold.lease`), kept while a batch still reads the job
    outcome: Outcome
    receive: Receive
    watcher: asyncio.Task | None = None  # waits for the client to go away once the body is in
    gone: Disconnected | None = None  # set by the watcher when it did

    async def body(self) -> bytes | bytearray:
        """The whole body, refused with 413 past max_body_bytes (before reading when Content-Length says so);
        from then on the client is watched: if it goes away, the request's work is cancelled."""
        body = await read_body(self.receive, self.headers.get("content-length"), self.runtime.settings.max_body_bytes)
        self.watcher = asyncio.ensure_future(self._watch(asyncio.current_task(), len(body)))
        return body

    async def _watch(self, work: asyncio.Task | None, received: int) -> None:
        """After the body, a receive returns only when the client disconnects (or the response is complete: the
        watcher is cancelled before any response is sent)."""
        if (await self.receive())["type"] == "http.disconnect" and work is not None:
            self.gone = Disconnected(received, "after its whole body, before the answer")
            work.cancel()


Handler = Callable[[Call], Awaitable[Reply]]


async def read_body(receive: Receive, declared: str | None, limit: int) -> bytes | bytearray:
    """One buffer grown as the chunks arrive (413 past `limit`); a lone chunk is kept as it came."""
    size = int(declared) if declared is not None and ascii_count(declared) else None
    if size is not None and size > limit:
        raise body_too_large(size, limit)
    message = await receive()
    if message["type"] == "http.disconnect":
        raise _gone_uploading(0, size)
    first = message.get("body", b"")
    if not message.get("more_body", False):  # the common case: the whole body in one message, no copy
        if len(first) > limit:
            raise body_too_large(None, limit)
        return first
    buf = bytearray()  # grown, not sized up front: zero-filling 64 MiB at once would stall the event loop ~60 ms
    while True:
        chunk = message.get("body", b"")
        if len(buf) + len(chunk) > limit:
            raise body_too_large(None, limit)
        buf += chunk  # a large bytearray grows by remapping its pages: no copy of what came before
        if not message.get("more_body", False):
            break
        message = await receive()
        if message["type"] == "http.disconnect":
            raise _gone_uploading(len(buf), size)
    return buf


def _gone_uploading(received: int, declared: int | None) -> Disconnected:
    of = f" of the {declared} declared" if declared is not None else " of a chunked body"
    return Disconnected(received, f"before its body was complete ({received}{of})")


def error_body(exc: ApiError) -> tuple[bytes, list[tuple[bytes, bytes]]]:
    """`{"error": "..."}` and its headers, as every route answers an error."""
    content = orjson.dumps({"error": exc.message})
    return content, [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in exc.headers.items()]


async def send_response(
    send: Send, status: int, content: bytes, media_type: str, headers: list[tuple[bytes, bytes]]
) -> None:
    head = [(b"content-type", media_type.encode()), (b"content-length", str(len(content)).encode()), *headers]
    await send({"type": "http.response.start", "status": status, "headers": head})
    await send({"type": "http.response.body", "body": content})


async def serve(runtime: Runtime, handler: Handler, model: str, scope: Scope, receive: Receive, send: Send) -> None:
    """The one request pipeline of the inference routes: token, model, handler, metrics, response (none to a
    client that went away)."""
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
    try:
        check_token(runtime.settings, headers.get("authorization"))  # before the metrics, as a route dependency was
        with runtime.serving(model) as (outcome, hold):
            call = Call(runtime, runtime.served(model), model, headers, hold, outcome, receive)
            reply = await _watched(handler, call)
    except Disconnected:  # counted and logged by track; nobody is left to read an answer
        return
    except ApiError as exc:
        content, extra = error_body(exc)
        await send_response(send, exc.status, content, "application/json", extra)
        return
    extra = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in reply.headers.items()]
    extra.append((b"server-timing", outcome.server_timing().encode()))
    await send_response(send, 200, reply.content, reply.media_type, extra)


async def _watched(handler: Handler, call: Call) -> Reply:
    """The handler, its cancellation by the watcher turned into `Disconnected`; the watcher ends with it."""
    try:
        return await _guarded(handler, call)
    except asyncio.CancelledError:
        if call.gone is None:  # cancelled by the server (the drain's deadline): not the client's doing
            raise
        task = asyncio.current_task()
        assert task is not None  # a coroutine run as a task
        task.uncancel()  # the watcher's cancel, handled here
        raise call.gone from None
    finally:
        if call.watcher is not None:
            call.watcher.cancel()


async def _guarded(handler: Handler, call: Call) -> Reply:
    """The handler, with anything but an ApiError turned into a 500 that names no internals (logged here)."""
    try:
        return await handler(call)
    except (ApiError, Disconnected):
        raise
    except Exception:
        log.exception("%s: unexpected failure serving a request", call.model)
        raise ApiError(500, f"{call.model}: internal error serving this request; see the server log") from None


class FastPath:
    """ASGI middleware: POST to an inference path is served here; anything else goes to `app`."""

    def __init__(self, app: ASGIApp, runtime: Runtime, routes: dict[tuple[str, str], Handler]) -> None:
        self.app, self.runtime, self.routes = app, runtime, routes  # routes: (version, action) -> handler

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            parts = scope["path"].split("/")  # "", version, "models", model, action
            if len(parts) == 5 and parts[0] == "" and parts[2] == "models" and parts[3]:
                handler = self.routes.get((parts[1], parts[4]))
                if handler is not None:
                    await serve(self.runtime, handler, parts[3], scope, receive, send)
                    return
        await self.app(scope, receive, send)


async def respond(request: Request, handler: Handler, model: str) -> Response:
    """The same pipeline for a request that reached FastAPI (an app built without `FastPath` in front)."""
    sent: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    await serve(request.app.state.runtime, handler, model, request.scope, request.receive, send)
    if not sent:  # the client went away (counted as 499): nobody reads this
        return Response(status_code=499)
    start, body = sent
    headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in start["headers"]}
    return Response(body["body"], status_code=start["status"], headers=headers)
