"""`create_app(settings)`: the FastAPI app, its lifespan (engines loaded once), routers and error handlers."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException

from service import openapi
from service.admission import Admission, Budget
from service.deps import error_response
from service.drain import Drain, DrainGate
from service.errors import CLIENT_GONE, ApiError, Disconnected
from service.fastpath import FastPath, Handler
from service.grpc import server as grpc_serving
from service.routes import ops, render, shm, v1, v2
from service.runtime import Runtime
from service.settings import Settings

log = logging.getLogger("plans.app")
LEAN_ROUTES: dict[tuple[str, str], Handler] = {
    ("v1", "predict"): v1.handle,
    ("v1", "render"): render.handle,
    ("v2", "infer"): v2.handle_infer,
}
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def create_app(settings: Settings) -> FastAPI:
    """The service for `settings`; nothing loads until the lifespan starts."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime = app.state.runtime
        try:
            await runtime.start()
            grpc_server = await grpc_serving.start(runtime, app.state.drain, app.state.budget)  # None: no gRPC port
        except Exception as exc:  # a missing, truncated or altered graph: say so in one line, then fail startup
            log.error("startup refused: %s", exc)
            logging.getLogger("uvicorn.error").addFilter(_AfterRefusal())
            raise
        try:
            yield
        finally:
            await grpc_serving.stop(grpc_server)
            await runtime.stop()

    app = FastAPI(
        title="plans",
        summary="PLAN-S style-conditioned BEV cost maps",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )  # served offline by service.openapi instead of from a CDN
    app.state.runtime = Runtime(settings)
    app.state.drain = Drain()  # set on SIGTERM by plans-serve: new requests 503 while admitted ones finish
    # Starlette runs the last-added middleware first: FastPath (the lean inference routes) goes in first, so that
    # DrainGate and Admission run in front of it as they do in front of FastAPI's routes.
    app.add_middleware(FastPath, runtime=app.state.runtime, routes=LEAN_ROUTES)
    app.add_middleware(DrainGate, drain=app.state.drain)
    budget = Budget(settings.max_connections, settings.inflight_budget)  # added last: outermost, before any body
    app.state.budget = budget  # gRPC's ModelInfer is admitted against the same one
    app.add_middleware(
        Admission,
        budget=budget,
        body_timeout_s=settings.body_timeout_s,
        max_body_bytes=settings.max_body_bytes,
        queue_full=app.state.runtime.queue_full,
    )
    routers = [v2.router, v2.infer_router, shm.router, ops.router]
    openapi.install(app, routers, token_set=settings.api_token is not None)
    # Starlette types a handler as taking any Exception, so one typed for its own class is refused: hence the ignores
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(HTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(Disconnected, _client_gone)  # type: ignore[arg-type]
    return app


class _AfterRefusal(logging.Filter):
    """On uvicorn's logger once startup was refused: drops its lifespan traceback and its "startup failed" line
    (the "startup refused:" line said it all), then removes itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            return True
        if str(record.msg).startswith("Application startup failed"):
            logging.getLogger("uvicorn.error").removeFilter(self)
        return False


async def _api_error(request: Request, exc: ApiError) -> Response:
    return error_response(exc)


async def _client_gone(request: Request, exc: Disconnected) -> Response:
    """A FastAPI route's client went away (the inference routes count theirs in Runtime.track): one line."""
    log.info("%s: %s", request.url.path, exc)
    return Response(status_code=CLIENT_GONE)  # nobody is left to read it


async def _http_error(request: Request, exc: HTTPException) -> Response:
    return error_response(ApiError(exc.status_code, f"{request.url.path}: {exc.detail}", dict(exc.headers or {})))


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
    return error_response(ApiError(422, f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"))


def create_app_from_env() -> FastAPI:
    """For `uvicorn --factory` and multi-worker runs: settings from the `PLANS_*` environment."""
    if not logging.getLogger().handlers:  # a spawned worker: log like the parent
        logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    return create_app(Settings())
