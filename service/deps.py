"""FastAPI dependencies as typed aliases, and the HTTP helpers every router shares."""

from __future__ import annotations

import hmac
import threading
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Request
from fastapi.responses import JSONResponse
from starlette.requests import ClientDisconnect

from model.contract import COST_SOURCES, OUTPUT_DTYPES, WIRE_DTYPES
from service import codec, kserve
from service.admission import DecodePool
from service.errors import ApiError, Disconnected
from service.runtime import Runtime
from service.settings import Settings
from service.shm import Lease, ReadOffLoop

T = TypeVar("T")


async def get_runtime(request: Request) -> Runtime:  # async: FastAPI runs a sync dependency in a worker thread
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def check_token(settings: Settings, authorization: str | None) -> None:
    """401 unless `Authorization: Bearer <api_token>` matches (constant-time); no-op without a token."""
    token = settings.api_token
    if token is None:
        return
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.get_secret_value().encode()):
        raise ApiError(401, "Authorization: missing or wrong bearer token", {"WWW-Authenticate": "Bearer"})


async def require_token(request: Request, runtime: RuntimeDep) -> None:
    """The token check as a router dependency (the lean inference routes call `check_token` themselves)."""
    check_token(runtime.settings, request.headers.get("authorization"))


Authorized = [Depends(require_token)]  # router-level: every inference route checks the token

_TENSOR = {
    "oneOf": [
        {
            "type": "object",
            "required": ["dtype", "shape", "data"],
            "properties": {
                "dtype": {"enum": list(WIRE_DTYPES)},
                "shape": {"type": "array", "items": {"type": "integer"}},
                "data": {"type": "string", "description": "bytes (msgpack bin) or base64 text (JSON)"},
            },
        },
        {"type": "array"},
    ]
}
_REQUEST = {
    "type": "object",
    "required": ["inputs"],
    "properties": {
        "inputs": {"type": "object", "additionalProperties": _TENSOR},
        "parameters": {
            "type": "object",
            "properties": {
                "lambda": {"type": "number"},
                "cost_source": {"enum": list(COST_SOURCES)},
                "outputs": {"type": "array", "items": {"type": "string"}},
                "output_dtype": {"enum": list(OUTPUT_DTYPES)},
            },
        },
    },
}
V1_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/msgpack": {"schema": _REQUEST}, "application/json": {"schema": _REQUEST}},
    }
}
V2_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"type": "object", "required": ["inputs"]}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


async def read_body(request: Request, limit: int) -> bytearray:
    """The raw body in one buffer (no list of chunks to join: the body costs its size once), refused with 413 as
    soon as it is known to exceed `limit` bytes (before decoding)."""
    declared = request.headers.get("content-length")
    size = int(declared) if declared is not None and kserve.ascii_count(declared) else None
    if size is not None and size > limit:
        raise codec.body_too_large(size, limit)
    buf = bytearray()  # grown chunk by chunk: a large realloc is a remap, and nothing is zero-filled up front
    try:
        async for chunk in request.stream():
            if len(buf) + len(chunk) > limit:
                raise codec.body_too_large(None, limit)
            buf += chunk
    except ClientDisconnect:
        raise Disconnected(len(buf), "before its body was complete") from None
    return buf


async def decode_off_loop(pool: DecodePool, nbytes: int, decode: Callable[..., T], *args: Any, lease: Lease) -> T:
    """`pool.run(nbytes, decode, *args)`, except that a decode running inline on the event loop (a small body)
    that reaches a large shared-memory read starts again in a worker thread: the copy out of the region (page
    faults on a fresh buffer, 100 ms and more for 64 MiB on a busy host) never stalls the loop. Nothing was read
    when it stops, and what it leased stays leased for the second run."""
    lease.loop_thread = threading.get_ident()
    try:
        return await pool.run(nbytes, decode, *args)
    except ReadOffLoop:
        lease.read_bytes = 0  # the inline run's small reads are done again, and counted again
        return await pool.run(max(nbytes, pool.threshold_bytes), decode, *args)
    finally:
        lease.loop_thread = None


def decode_v1(body: bytes | bytearray, fmt: str, max_bytes: int, lease: Lease) -> tuple[dict, object]:
    """A v1 body -> (its input arrays, its raw parameters): the part that may run off the event loop."""
    inputs, parameters = codec.request_parts(codec.load_body(body, fmt))
    return codec.decode_inputs(inputs, max_bytes, lease), parameters


def error_response(exc: ApiError) -> JSONResponse:
    """Every error, whatever the request's type: JSON `{"error": "..."}` with its status and headers."""
    return JSONResponse({"error": exc.message}, status_code=exc.status, headers=exc.headers)
