"""Lean ASGI endpoints for inference: v1 predict, v1 render and V2 infer answered without FastAPI.

`FastPath` sits inside the app's whole-app middlewares (drain, admission) and in front of FastAPI. It matches
the three inference paths (POST only) and runs them straight: token check, model lookup, one body buffer,
decode, infer, encode, send; another method on them is a 405. Everything else (ops routes, OpenAPI, docs) goes on
to FastAPI, which never sees these paths: their OpenAPI entries are declared in `service.openapi` only.

A client that goes away is noticed while its body arrives (the server's receive says `http.disconnect`) and,
once the body is in, by one task per request that waits on receive for that message and then cancels the
request's work: either way the request is counted as 499 (`Runtime.track`), logged in one line, and answered
nothing.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from service.asgi import ASGIApp, Receive, Scope, Send, header_pairs, read_body, send_error, send_response
from service.auth import check_bearer
from service.errors import ApiError, Disconnected
from service.metadata import check_version
from service.runtime import Outcome, Runtime, Served
from service.shm import Hold

log = logging.getLogger("plans.fastpath")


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


async def serve(
    runtime: Runtime, handler: Handler, model: str, scope: Scope, receive: Receive, send: Send, version: str = ""
) -> None:
    """The one request pipeline of the inference routes: token, model and version, handler, metrics, response
    (none to a client that went away)."""
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
    try:
        check_bearer(runtime.settings.api_token, headers.get("authorization"))  # before the metrics count it
        if version:
            runtime.served(model)  # an unknown model is named before its version
            check_version(model, version)
        with runtime.serving(model, "http", headers) as (outcome, hold):
            call = Call(runtime, runtime.served(model), model, headers, hold, outcome, receive)
            reply = await _watched(handler, call)
    except Disconnected:  # counted and logged by track; nobody is left to read an answer
        return
    except ApiError as exc:
        await send_error(send, exc)
        return
    extra = header_pairs(reply.headers)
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
    """ASGI middleware: an inference path is served here (POST; another method is a 405); anything else goes to
    `app`. FastAPI never sees these paths: `service.openapi.INFERENCE_PATHS` documents them."""

    def __init__(self, app: ASGIApp, runtime: Runtime, routes: dict[tuple[str, str], Handler]) -> None:
        self.app, self.runtime, self.routes = app, runtime, routes  # routes: (version, action) -> handler

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        match = self._match(scope["path"]) if scope["type"] == "http" else None
        if match is None:
            await self.app(scope, receive, send)
        elif scope["method"] != "POST":
            message = f"{scope['path']}: method {scope['method']} not allowed; inference takes POST"
            await send_error(send, ApiError(405, message, {"Allow": "POST"}))
        else:
            handler, model, version = match
            await serve(self.runtime, handler, model, scope, receive, send, version)

    def _match(self, path: str) -> tuple[Handler, str, str] | None:
        """(handler, model, version) of `/{protocol}/models/{model}/{action}` (version "") or of V2's
        `/v2/models/{model}/versions/{version}/infer` (the version is checked in `serve`)."""
        parts = path.split("/")  # "", protocol, "models", model, [ "versions", version, ] action
        if len(parts) < 5 or parts[0] != "" or parts[2] != "models" or not parts[3]:
            return None
        if len(parts) == 5:
            version = ""
        elif len(parts) == 7 and parts[1] == "v2" and parts[4] == "versions":
            version = parts[5]
        else:
            return None
        handler = self.routes.get((parts[1], parts[-1]))
        return None if handler is None else (handler, parts[3], version)
