"""The one error type the service raises for a request it will not serve (a 4xx, or 5xx, with a message), and
the one exception for a client that went away before its answer."""

from __future__ import annotations

import orjson


class ApiError(Exception):
    """An HTTP status and a message naming the field at fault; answered as JSON `{"error": message}`."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers or {}
        self.request_id: object = None  # the refused request's own id, when its protocol had read one


def error_content(message: str) -> bytes:
    """The body of every error answer, whatever the route or layer: `{"error": message}`."""
    return orjson.dumps({"error": message})


def bad_request(message: str) -> ApiError:
    return ApiError(400, message)


def unprocessable(message: str) -> ApiError:
    return ApiError(422, message)


def overloaded(message: str, retry_after_s: int = 1) -> ApiError:
    return ApiError(503, message, {"Retry-After": str(retry_after_s)})


class Disconnected(Exception):
    """The client went away before its answer (closed the connection, cancelled the call, or let its deadline
    pass): nothing is sent, and the request is counted under CLIENT_GONE and logged in one line."""

    def __init__(self, received: int, when: str) -> None:
        super().__init__(f"client went away after {received} bytes, {when}; nothing sent")
        self.received, self.when = received, when


CLIENT_GONE = 499  # the status a request whose client went away is counted under (nginx's "client closed request")
