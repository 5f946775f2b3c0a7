"""FastAPI dependencies as typed aliases, and the HTTP helpers every router shares."""
from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.responses import JSONResponse

from service import codec
from service.errors import ApiError
from service.runtime import Runtime
from service.shm import Lease


async def get_runtime(request: Request) -> Runtime:  # async: FastAPI runs a sync dependency in a worker thread
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def require_token(request: Request, runtime: RuntimeDep) -> None:
    """401 unless `Authorization: Bearer <api_token>` matches (constant-time); no-op without a token."""
    token = runtime.settings.api_token
    if token is None:
        return
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.get_secret_value().encode()):
        raise ApiError(401, "Authorization: missing or wrong bearer token", {"WWW-Authenticate": "Bearer"})


Authorized = [Depends(require_token)]  # router-level: every inference route checks the token

_TENSOR = {"oneOf": [{"type": "object", "required": ["dtype", "shape", "data"], "properties": {
    "dtype": {"enum": ["float32", "float16", "uint8", "int64"]}, "shape": {"type": "array", "items": {"type": "integer"}},
    "data": {"type": "string", "description": "bytes (msgpack bin) or base64 text (JSON)"}}}, {"type": "array"}]}
_REQUEST = {"type": "object", "required": ["inputs"], "properties": {
    "inputs": {"type": "object", "additionalProperties": _TENSOR},
    "parameters": {"type": "object", "properties": {"lambda": {"type": "number"}, "cost_source": {"enum": ["learned", "rule", "residual"]},
                                                    "outputs": {"type": "array", "items": {"type": "string"}},
                                                    "output_dtype": {"enum": ["float32", "float16"]}}}}}
V1_BODY = {"requestBody": {"required": True, "content": {"application/msgpack": {"schema": _REQUEST}, "application/json": {"schema": _REQUEST}}}}
V2_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": {"type": "object", "required": ["inputs"]}},
                                                          "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}}


async def read_body(request: Request, limit: int) -> bytes:
    """The raw body, refused with 413 as soon as it is known to exceed `limit` bytes (before decoding)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ApiError(413, f"body: {declared} bytes, over max_body_bytes={limit}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ApiError(413, f"body: over max_body_bytes={limit}")
        chunks.append(chunk)
    return b"".join(chunks)


async def read_v1_request(request: Request, runtime: Runtime, lease: Lease) -> tuple[str, dict, object]:
    """A v1 body (msgpack or JSON) -> (its format, decoded input arrays, raw parameters)."""
    fmt = codec.body_format(request.headers.get("content-type"))
    body = codec.load_body(await read_body(request, runtime.settings.max_body_bytes), fmt)
    inputs, parameters = codec.request_parts(body)
    return fmt, codec.decode_inputs(inputs, runtime.settings.max_body_bytes, lease), parameters


def error_response(exc: ApiError) -> JSONResponse:
    """Every error, whatever the request's type: JSON `{"error": "..."}` with its status and headers."""
    return JSONResponse({"error": exc.message}, status_code=exc.status, headers=exc.headers)
