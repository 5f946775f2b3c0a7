"""Our HTTP statuses as gRPC codes, so that an error means the same on both protocols."""

from __future__ import annotations

import grpc

CODES = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    403: grpc.StatusCode.PERMISSION_DENIED,  # a shared-memory key or object that may not be registered
    404: grpc.StatusCode.NOT_FOUND,
    408: grpc.StatusCode.DEADLINE_EXCEEDED,  # a message that did not arrive within PLANS_BODY_TIMEOUT_S
    409: grpc.StatusCode.FAILED_PRECONDITION,  # a shared-memory region still in use
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
}


def code_for(status: int) -> grpc.StatusCode:
    """The gRPC code of an ApiError's status; INTERNAL for anything unmapped (a bug, not the client's fault)."""
    return CODES.get(status, grpc.StatusCode.INTERNAL)
