"""The ASGI types every middleware and the fast path share, and the one way an answer is written straight to ASGI."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from service.codec import body_too_large
from service.errors import ApiError, Disconnected, error_content

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
JSON = "application/json"


def ascii_count(text: str) -> bool:
    """Whether a header value is a length `int` can read cheaply: 1 to 19 ASCII digits (`str.isdigit` alone takes
    superscripts such as '\\xb2', which `int` refuses, and `int` refuses more than 4300 digits)."""
    return 0 < len(text) < 20 and text.isascii() and text.isdigit()


def header_pairs(headers: dict[str, str]) -> list[tuple[bytes, bytes]]:
    """Response headers as ASGI's lower-case latin-1 pairs."""
    return [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers.items()]


async def send_response(
    send: Send, status: int, content: bytes, media_type: str, headers: list[tuple[bytes, bytes]]
) -> None:
    """A whole answer in two messages: the start (type, length, `headers`) and the body."""
    head = [(b"content-type", media_type.encode()), (b"content-length", str(len(content)).encode()), *headers]
    await send({"type": "http.response.start", "status": status, "headers": head})
    await send({"type": "http.response.body", "body": content})


async def send_error(send: Send, exc: ApiError) -> None:
    """An error as every route answers one: `{"error": message}` JSON with its status and headers."""
    await send_response(send, exc.status, error_content(exc.message), JSON, header_pairs(exc.headers))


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
