"""FastAPI dependencies as typed aliases, and the error answer of the FastAPI routes (ops, metadata, shared memory)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.responses import Response

from service.asgi import JSON
from service.auth import check_bearer
from service.errors import ApiError, error_content
from service.runtime import Runtime


async def get_runtime(request: Request) -> Runtime:  # async: FastAPI runs a sync dependency in a worker thread
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def require_token(request: Request, runtime: RuntimeDep) -> None:
    """The token check as a router dependency (the fast path's inference routes call `check_bearer` themselves)."""
    check_bearer(runtime.settings.api_token, request.headers.get("authorization"))


Authorized = [Depends(require_token)]  # router-level: every route of a router that takes it checks the token


def error_response(exc: ApiError) -> Response:
    """An error answered by a FastAPI route: the one error body (`service.errors.error_content`)."""
    return Response(error_content(exc.message), status_code=exc.status, headers=exc.headers, media_type=JSON)
