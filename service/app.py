"""`create_app(settings)`: the FastAPI app, its lifespan (engines loaded once), routers and error handlers."""
from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from typing import AsyncIterator

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from service.deps import error_response
from service.drain import Drain, DrainGate
from service.errors import ApiError
from service.routes import ops, render, shm, v1, v2
from service.runtime import Runtime
from service.settings import Settings

log = logging.getLogger("plans.app")
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def create_app(settings: Settings) -> FastAPI:
    """The service for `settings`; nothing loads until the lifespan starts."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime = app.state.runtime
        try:
            await runtime.start()
        except Exception as exc:  # a missing, truncated or altered graph: say so in one line, then fail startup
            log.error("startup refused: %s", exc)
            raise
        try:
            yield
        finally:
            await runtime.stop()

    app = FastAPI(title="plans", summary="PLAN-S style-conditioned BEV cost maps", lifespan=lifespan)
    app.state.runtime = Runtime(settings)
    app.state.drain = Drain()  # set on SIGTERM by plans-serve: new requests 503 while admitted ones finish
    app.add_middleware(DrainGate, drain=app.state.drain)
    for router in (v1.router, v2.router, v2.infer_router, shm.router, render.router, ops.router):
        app.include_router(router)
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(HTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    return app


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    return error_response(exc)


async def _http_error(request: Request, exc: HTTPException) -> JSONResponse:
    return JSONResponse({"error": f"{request.url.path}: {exc.detail}"}, status_code=exc.status_code, headers=exc.headers)


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
    return JSONResponse({"error": f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"}, status_code=422)


def create_app_from_env() -> FastAPI:
    """For `uvicorn --factory` and multi-worker runs: settings from the `PLANS_*` environment."""
    if not logging.getLogger().handlers:  # a spawned worker: log like the parent
        logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    return create_app(Settings())
