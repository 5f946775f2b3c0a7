"""uvicorn's httptools protocol with the bounds it lacks, on every connection before any ASGI code runs.

- Request line and headers: while a request's headers are incomplete, at most `max_header_bytes` of what arrives
  is handed to the parser; past that, or past `max_headers` headers, one value of `max_header_value_bytes` or a
  URL of `max_url_bytes`, the connection is answered 431 (414 for the URL) and closed. httptools and uvicorn keep
  every header and grow the URL and each value by concatenation, so without the byte cap a header flood costs
  memory without bound and time quadratic in its size; with it, at most the cap is ever kept or copied.
- Deadlines: a connection that sends nothing within `idle_timeout_s` of opening is closed; once a request's first
  byte came, its headers must be complete within `header_timeout_s` (uvicorn arms no timer before a request's
  headers: its keep-alive timer runs only between requests and is cancelled by the next request's first byte).
- Open connections: at most `max_open`. A connection opened past it closes the one that has waited longest with
  no request in the app (idle, kept alive between requests, or still sending its headers), so a flood of idle
  sockets cannot keep a probe out. Requests in flight are bounded by the app's admission (service/admission.py),
  not here: uvicorn's `limit_concurrency` counts open sockets, and 600 idle ones made every probe a 503.
- Sending: once an answer fills the write buffer past its high-water mark, the client must take it within
  `send_timeout_s`, else the connection is aborted and the buffer freed (closing would wait to flush it). While
  it waits, the buffered bytes count against the budget that admitted the request (`admission.BUDGET_KEY`).
"""

from __future__ import annotations

import asyncio
import logging
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.admission import BUDGET_KEY, Budget
from service.errors import error_content
from service.settings import Settings

log = logging.getLogger("plans.http")
REASONS = {414: "URI Too Long", 431: "Request Header Fields Too Large"}
NAME_SHOWN = 64  # characters of a header's name that a 431 repeats


@dataclass(frozen=True)
class Limits:
    """What one connection may send and hold (the settings of the same names, see service/settings.py)."""

    max_header_bytes: int
    max_headers: int
    max_header_value_bytes: int
    max_url_bytes: int
    idle_timeout_s: float
    header_timeout_s: float
    send_timeout_s: float
    max_open: int

    @classmethod
    def of(cls, settings: Settings, max_open: int | None = None) -> Limits:
        return cls(
            max_header_bytes=settings.max_header_bytes,
            max_headers=settings.max_headers,
            max_header_value_bytes=settings.max_header_value_bytes,
            max_url_bytes=settings.max_url_bytes,
            idle_timeout_s=settings.idle_timeout_s,
            header_timeout_s=settings.body_timeout_s,
            send_timeout_s=settings.send_timeout_s,
            max_open=max_open or settings.max_open_connections,
        )


class Refused(Exception):
    """A cap passed inside a parser callback; httptools turns it into a parser error, answered with `status`."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status, self.message = status, message


def bounded_protocol(limits: Limits, base: type = HttpToolsProtocol) -> type:
    """uvicorn's httptools protocol class `base` under `limits`; each class has its own register of waiting
    connections, so build one per server."""
    if not issubclass(base, HttpToolsProtocol):
        raise TypeError(f"bounded_protocol extends uvicorn's httptools protocol, not {base.__name__}")
    waiting: OrderedDict[Any, None] = OrderedDict()  # connections with no request in the app, longest waiting first

    class Bounded(base):
        _timer: asyncio.TimerHandle | None = None  # the idle or header deadline
        _send_timer: asyncio.TimerHandle | None = None
        _in_head = True  # no request yet, between requests, or a request's line and headers still arriving
        _head_bytes = 0  # handed to the parser since the last request's headers completed
        _headers = 0
        _url_bytes = 0
        _refusal: Refused | None = None
        _held: tuple[Budget, int] | None = None  # unsent answer bytes counted against a budget

        def connection_made(self, transport: asyncio.Transport) -> None:
            super().connection_made(transport)
            self._arm(limits.idle_timeout_s)
            if len(self.connections) > limits.max_open:
                self._make_room()
            if not self.transport.is_closing():
                waiting[self] = None

        def _make_room(self) -> None:
            """Close the connection that has waited longest with no request in the app; this one if none has."""
            oldest = next(iter(waiting), self)
            waiting.pop(oldest, None)
            oldest.transport.close()

        def connection_lost(self, exc: Exception | None) -> None:
            waiting.pop(self, None)
            self._cancel("_timer")
            self._cancel("_send_timer")
            self._release()
            super().connection_lost(exc)

        # -- the request line and headers ----------------------------------------------------------------
        def data_received(self, data: bytes) -> None:
            if not self._in_head or len(data) <= limits.max_header_bytes - self._head_bytes:  # the usual reads
                self._head_bytes += len(data) if self._in_head else 0
                super().data_received(data)
            else:
                self._feed_bounded(memoryview(data))

        def _feed_bounded(self, view: memoryview) -> None:
            """Past the room left for the headers, feed them only up to it: the parser never keeps more."""
            while view and not self.transport.is_closing():
                if not self._in_head:  # a body: admission and the routes bound it
                    super().data_received(view)
                    return
                room = limits.max_header_bytes - self._head_bytes
                if room <= 0:
                    self._answer(
                        431,
                        f"headers: the request line and headers exceed {limits.max_header_bytes} bytes "
                        "(PLANS_MAX_HEADER_BYTES)",
                    )
                    return
                piece, view = view[:room], view[room:]
                self._head_bytes += len(piece)
                super().data_received(piece)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._headers = self._url_bytes = 0
            self._arm(limits.header_timeout_s)  # from the first byte, the headers have their own deadline

        def on_url(self, url: bytes) -> None:
            self._url_bytes += len(url)
            if self._url_bytes > limits.max_url_bytes:
                raise self._refuse(414, f"url: over {limits.max_url_bytes} bytes (PLANS_MAX_URL_BYTES)")
            super().on_url(url)

        def on_header(self, name: bytes, value: bytes) -> None:
            self._headers += 1
            if self._headers > limits.max_headers:
                raise self._refuse(431, f"headers: more than {limits.max_headers} (PLANS_MAX_HEADERS)")
            if len(value) > limits.max_header_value_bytes:
                shown = name[:NAME_SHOWN].decode("latin-1").lower()
                raise self._refuse(
                    431,
                    f"headers.{shown}: {len(value)} bytes, over {limits.max_header_value_bytes} "
                    "(PLANS_MAX_HEADER_VALUE_BYTES)",
                )
            super().on_header(name, value)

        def on_headers_complete(self) -> None:
            self._in_head, self._head_bytes = False, 0
            self._cancel("_timer")
            waiting.pop(self, None)
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            self._in_head = True  # what follows is the next request's line
            super().on_message_complete()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
                waiting[self] = None  # kept alive with nothing in the app: uvicorn's keep-alive timer runs

        def _refuse(self, status: int, message: str) -> Refused:
            self._refusal = Refused(status, message)
            return self._refusal

        def send_400_response(self, msg: str) -> None:
            """uvicorn answers every parser error so; one raised by a cap is answered with the cap's status."""
            if self._refusal is None:
                super().send_400_response(msg)
            else:
                self._answer(self._refusal.status, self._refusal.message)

        def _answer(self, status: int, message: str) -> None:
            """`{"error": message}` straight on the transport, then close: no request of this reached the app."""
            body = error_content(message)
            head = [f"HTTP/1.1 {status} {REASONS[status]}\r\n".encode()]
            head += [name + b": " + value + b"\r\n" for name, value in self.server_state.default_headers]
            head.append(f"content-type: application/json\r\ncontent-length: {len(body)}\r\n".encode())
            head.append(b"connection: close\r\n\r\n")
            if self.cycle is None or self.cycle.response_complete:  # else it would cut into an answer being sent
                self.transport.write(b"".join(head) + body)
            self.transport.close()

        # -- deadlines ------------------------------------------------------------------------------------
        def _arm(self, timeout_s: float) -> None:
            self._cancel("_timer")
            self._timer = self.loop.call_later(timeout_s, self._late)

        def _cancel(self, name: str) -> None:
            timer = getattr(self, name)
            if timer is not None:
                timer.cancel()
                setattr(self, name, None)

        def _late(self) -> None:
            self._timer = None
            if not self.transport.is_closing():
                self.transport.close()  # nothing, or no complete headers, came in time: there is no request

        # -- sending --------------------------------------------------------------------------------------
        def pause_writing(self) -> None:
            super().pause_writing()
            self._send_timer = self.loop.call_later(limits.send_timeout_s, self._unsent)
            budget = self.cycle.scope.get(BUDGET_KEY) if self.cycle is not None else None
            if budget is not None:
                held = self.transport.get_write_buffer_size()
                budget.bytes += held
                self._held = (budget, held)

        def resume_writing(self) -> None:
            self._cancel("_send_timer")
            self._release()
            super().resume_writing()

        def _release(self) -> None:
            if self._held is not None:
                budget, held = self._held
                budget.bytes -= held
                self._held = None

        def _unsent(self) -> None:
            self._send_timer = None
            log.info(
                "send: the client took no answer for %g s (PLANS_SEND_TIMEOUT_S); dropped %d unsent bytes and the "
                "connection",
                limits.send_timeout_s,
                self.transport.get_write_buffer_size(),
            )
            self.transport.abort()  # frees the buffer now

    return Bounded
