"""The OpenAPI document as the service really answers, and its /docs and /redoc pages served offline.

Every error is `{"error": "..."}` (ErrorBody); routes declare the statuses they can return with `errors(...)`.
The Swagger UI and ReDoc assets come from the pinned fastapi-offline package, read once when the app is built
and answered from memory, so that the pages work without a network and no request reaches the filesystem.
"""

from __future__ import annotations

import copy
from functools import cache
from importlib.resources import files
from typing import Any

from fastapi import APIRouter, FastAPI, Response
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from model.contract import COST_SOURCES, OUTPUT_DTYPES, WIRE_DTYPES
from service.codec import OUTPUT_FORMATS
from service.deps import require_token
from service.errors import ApiError

STATUS_TEXT = {
    400: "malformed body, tensor or parameter; the message names the field",
    401: "missing or wrong `Authorization: Bearer <token>` (only when PLANS_API_TOKEN is set)",
    403: "a shared-memory key the server may not open",
    404: "unknown model (or shared-memory region)",
    409: "shared-memory region already registered, or in use by a request",
    408: "headers or a body chunk not received within PLANS_BODY_TIMEOUT_S (the connection is closed)",
    413: "body, or a tensor's declared size, over the limit",
    415: "Content-Type or Content-Encoding not served",
    422: "wrong shape or dtype, a size outside its range, NaN or Inf",
    500: "the engine failed on this request (not retryable; the server log has the cause)",
    503: "queue full, over the admission budget, draining after SIGTERM, or models still loading (see Retry-After)",
    504: "waited in the queue past PLANS_REQUEST_TIMEOUT_S",
}
INFERENCE = (
    400,
    401,
    404,
    408,
    413,
    415,
    422,
    500,
    503,
    504,
)  # what a predict, render or infer request can be answered
ASSETS = {  # file of fastapi-offline's static folder -> media type
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "redoc.standalone.js": "text/javascript",
    "favicon.png": "image/png",
}
ASSET_PREFIX = "/docs/assets"
BEARER = "bearer"


class ErrorBody(BaseModel):
    """Every error answer, whatever the route and the request's content type."""

    error: str = Field(description="the field at fault, then what was expected: `inputs.bev.shape: ...`")


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """The `responses=` entries of a route that can answer these error statuses."""
    return {s: {"model": ErrorBody, "description": STATUS_TEXT[s]} for s in statuses}


def _tensor(lists: str) -> dict[str, Any]:
    """A v1 tensor: a typed map, or a nested list of numbers (`lists` says when)."""
    return {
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
            {"type": "array", "description": f"a nested list of numbers ({lists})"},
        ]
    }


_REQUEST = {
    "type": "object",
    "required": ["inputs"],
    "properties": {
        "inputs": {"type": "object", "additionalProperties": _tensor("JSON")},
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


def _tensor_maps(description: str) -> dict[str, Any]:
    tensor = _tensor("JSON, output_format=list")
    answer = {
        "type": "object",
        "required": ["model", "outputs", "batch_size", "timing"],
        "properties": {
            "model": {"type": "string"},
            "outputs": {"type": "object", "additionalProperties": tensor},
            "batch_size": {"type": "integer"},
            "timing": {
                "type": "object",
                "additionalProperties": {"type": "number"},
                "description": "queue_ms, compute_ms, total_ms",
            },
        },
    }
    return {
        "description": description,
        "content": {"application/msgpack": {"schema": answer}, "application/json": {"schema": answer}},
    }


V1_ANSWER = {200: _tensor_maps("the outputs by name, in the request's content type (or Accept's)")}
_V2_OUTPUT = {
    "type": "object",
    "required": ["name", "datatype", "shape"],
    "properties": {
        "name": {"type": "string"},
        "datatype": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer"}},
        "data": {"type": "array"},
    },
}
V2_ANSWER = {
    200: {
        "description": "V2 infer response: JSON, or a JSON header and binary tails",
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["model_name", "outputs"],
                    "properties": {
                        "model_name": {"type": "string"},
                        "id": {"type": "string"},
                        "parameters": {"type": "object"},
                        "outputs": {"type": "array", "items": _V2_OUTPUT},
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


def v1_predict_body(body: dict[str, Any]) -> dict[str, Any]:
    """The v1 request body schema plus predict's own `output_format` parameter (render does not take it)."""
    out = copy.deepcopy(body)
    for media in out["requestBody"]["content"].values():
        media["schema"]["properties"]["parameters"]["properties"]["output_format"] = {
            "enum": list(OUTPUT_FORMATS),
            "description": "JSON answers: base64 tensors or nested lists (default: as the inputs)",
        }
    return out


async def predict(model: str) -> Response:
    """Run the model on the body's `inputs` with its `parameters`."""
    raise NotImplementedError  # documented only: `service.fastpath` answers it (`service.routes.v1.handle`)


async def render(model: str) -> Response:
    """Sample 0 of the request: four channel panels with metre axes and colour bars; anchors coloured by fused score,
    the chosen one white and the native best (highest input score) cyan; or the predicted waypoints. Past
    PLANS_RENDER_MAX_ANCHORS (1024) anchors only the chosen, the native best and the highest fused scores are drawn."""
    raise NotImplementedError  # documented only: `service.routes.render.handle` answers it


async def infer(model: str) -> Response:
    """Inputs as JSON data or binary tails; `lambda`, `cost_source`, `output_dtype` as request parameters."""
    raise NotImplementedError  # documented only: `service.routes.v2.handle_infer` answers it


async def infer_version(model: str, version: str) -> Response:
    """V2 infer at the served version (Triton's optional version segment); any other version is a 404."""
    raise NotImplementedError  # documented only: `service.routes.v2.handle_infer` answers it


def inference_routes() -> list[APIRoute]:
    """The fast path's operations (`service.fastpath`), declared for the document only: never mounted, so
    their endpoints never run and the fast path's handlers are the one path of each."""
    router = APIRouter()
    png = {200: {"description": "a PNG: a panel per cost channel", "content": {"image/png": {}}}}
    operations = (
        ("/v1/models/{model}/predict", predict, "v1", v1_predict_body(V1_BODY), V1_ANSWER),
        ("/v1/models/{model}/render", render, "render", V1_BODY, png),
        ("/v2/models/{model}/infer", infer, "v2", V2_BODY, V2_ANSWER),
        ("/v2/models/{model}/versions/{version}/infer", infer_version, "v2", V2_BODY, V2_ANSWER),
    )
    for path, endpoint, tag, body, answers in operations:
        router.add_api_route(
            path,
            endpoint,
            methods=["POST"],
            tags=[tag],
            response_class=Response,
            openapi_extra=body,
            responses=answers | errors(*INFERENCE),
        )
    return [r for r in router.routes if isinstance(r, APIRoute)]


INFERENCE_PATHS = inference_routes()


def guarded_operations(routers: list[APIRouter]) -> set[tuple[str, str]]:
    """(method, path) of every route behind the token: the inference operations and the routes of the routers
    that depend on `require_token`."""
    locked = [r for r in routers if any(d.dependency is require_token for d in r.dependencies)]
    routes = [route for router in locked for route in router.routes if isinstance(route, APIRoute)]
    return {(m.lower(), route.path) for route in [*routes, *INFERENCE_PATHS] for m in route.methods or ()}


def document(app: FastAPI, guarded: set[tuple[str, str]]) -> dict[str, Any]:
    """The app's OpenAPI document: FastAPI's with the fast path's operations, without its never-used
    validation-error model, plus the bearer scheme on the `guarded` operations (empty when no token is set)."""
    routes = [*app.routes, *INFERENCE_PATHS]
    doc = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=routes)
    for path, operations in doc["paths"].items():
        for method, operation in operations.items():
            default = operation["responses"].get("422", {}).get("content", {}).get("application/json", {})
            if default.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):  # str path params never fail
                del operation["responses"]["422"]
            if (method, path) in guarded:
                operation["security"] = [{BEARER: []}]
    schemas = doc.get("components", {}).get("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    if guarded:
        doc.setdefault("components", {})["securitySchemes"] = {BEARER: {"type": "http", "scheme": "bearer"}}
    return doc


def install(app: FastAPI, routers: list[APIRouter], token_set: bool) -> None:
    """Include `routers`, serve the corrected document at /openapi.json (built once, on first use) and the
    offline doc pages."""
    for router in routers:
        app.include_router(router)
    guarded = guarded_operations(routers) if token_set else set()

    @cache
    def openapi() -> dict[str, Any]:
        return document(app, guarded)

    app.openapi = openapi  # type: ignore[method-assign]
    app.include_router(docs_router(app.title, app.openapi_url or "/openapi.json"))


@cache
def asset_bytes() -> dict[str, bytes]:
    """The doc pages' scripts, style and icon, read once per process."""
    static = files("fastapi_offline") / "static"
    return {name: (static / name).read_bytes() for name in ASSETS}


def docs_router(title: str, openapi_url: str) -> APIRouter:
    """/docs (Swagger UI), /redoc (ReDoc) and their assets, none in the schema."""
    router = APIRouter(include_in_schema=False)
    assets = asset_bytes()

    @router.get("/docs")
    async def swagger() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{title} - Swagger UI",
            swagger_js_url=f"{ASSET_PREFIX}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSET_PREFIX}/swagger-ui.css",
            swagger_favicon_url=f"{ASSET_PREFIX}/favicon.png",
        )

    @router.get("/redoc")
    async def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=openapi_url,
            title=f"{title} - ReDoc",
            redoc_js_url=f"{ASSET_PREFIX}/redoc.standalone.js",
            redoc_favicon_url=f"{ASSET_PREFIX}/favicon.png",
            with_google_fonts=False,
        )

    @router.get(ASSET_PREFIX + "/{name}")
    async def asset(name: str) -> Response:
        if name not in assets:
            raise ApiError(404, f"{ASSET_PREFIX}/{name}: no such asset; there are {', '.join(assets)}")
        return Response(assets[name], media_type=ASSETS[name], headers={"Cache-Control": "max-age=86400"})

    return router
