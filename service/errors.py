"""The one error type the service raises for a request it will not serve: a 4xx (or 503/504) with a message."""

from __future__ import annotations


class ApiError(Exception):
    """An HTTP status and a message naming the field at fault; answered as JSON `{"error": message}`."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers or {}


def bad_request(message: str) -> ApiError:
    return ApiError(400, message)


def unprocessable(message: str) -> ApiError:
    return ApiError(422, message)


def overloaded(message: str, retry_after_s: int = 1) -> ApiError:
    return ApiError(503, message, {"Retry-After": str(retry_after_s)})
