"""The KServe V2 / Open Inference Protocol routes, so that `tritonclient.http` works unchanged.

`POST /v2/models/{model}/infer` is served by `service.fastpath` (`handle_infer`); its OpenAPI entry is
`service.openapi.INFERENCE_PATHS`. The metadata answers come from `service.metadata`, shared with gRPC.
"""

from __future__ import annotations

from fastapi import APIRouter, Response

from service import metadata
from service.asgi import ascii_count
from service.codec import JSON_SCAN_BYTES
from service.deps import Authorized, RuntimeDep
from service.errors import ApiError, overloaded
from service.fastpath import Call, Reply
from service.openapi import errors
from service.protocol.v2 import HEADER_LENGTH, from_v2, to_v2

router = APIRouter(tags=["v2"])
infer_router = APIRouter(tags=["v2"], dependencies=Authorized)


@router.get("/v2", responses=errors(503))
async def server_metadata(runtime: RuntimeDep) -> dict[str, object]:
    """Server name, version and the protocol extensions served."""
    return metadata.server(runtime)


@router.get("/v2/health/live")
async def live() -> Response:
    return Response(status_code=200)


@router.get("/v2/health/ready", responses=errors(503))
async def ready(runtime: RuntimeDep) -> Response:
    """200 once every model is loaded and warm; 503 before."""
    if not runtime.ready:
        raise overloaded("server: models are still loading")
    return Response(status_code=200)


@infer_router.get("/v2/models/stats", responses=errors(401, 503))
async def all_statistics(runtime: RuntimeDep) -> dict[str, object]:
    """Triton's statistics of every model (declared before `/v2/models/{model}`, which would take "stats")."""
    for name in runtime.settings.models:
        runtime.served(name)  # 503 while one still loads
    return runtime.statistics.models(list(runtime.settings.models))


@infer_router.get("/v2/models/{model}/stats", responses=errors(401, 404, 503))
async def model_statistics(model: str, runtime: RuntimeDep) -> dict[str, object]:
    """Triton's statistics of one model, every worker's together: success and fail counts, nanoseconds in the
    queue, compute input, infer and output, engine calls per batch size, the last inference (ms since the epoch).
    They are the counters `/metrics` exposes (success is `plans_request_total{status="200"}`)."""
    runtime.served(model)
    return runtime.statistics.models([model])


@infer_router.get("/v2/models/{model}", responses=errors(401, 404, 503))
async def model_metadata(model: str, runtime: RuntimeDep) -> dict[str, object]:
    """Every input any cost source takes (lambda is a parameter) and every output; `parameters` names the cost
    sources, the preset's config and (a preset that fuses rewards) each source's `cost_calibration`."""
    return metadata.model(model, runtime.served(model).api)


@infer_router.get("/v2/models/{model}/config", responses=errors(401, 404, 503))
async def model_config(model: str, runtime: RuntimeDep) -> dict[str, object]:
    """Triton's model configuration (its JSON form of model_config.proto), what perf_analyzer and model-analyzer
    read: inputs and outputs without the batch axis, max_batch_size, dynamic batching, instances per worker, and
    `parameters` with the cost sources and their `cost_calibration`."""
    return metadata.config(model, runtime.served(model).api)


@router.get("/v2/models/{model}/ready", responses=errors(404, 503))
async def model_ready(model: str, runtime: RuntimeDep) -> Response:
    runtime.served(model)
    return Response(status_code=200)


VERSIONED = "/v2/models/{model}/versions/{version}"  # Triton's optional version segment: only MODEL_VERSION exists


def served_version(runtime: RuntimeDep, model: str, version: str) -> None:
    """404 for an unknown model (named first), then for a version other than the one served."""
    runtime.served(model)
    metadata.check_version(model, version)


@infer_router.get(VERSIONED + "/stats", responses=errors(401, 404, 503))
async def version_statistics(model: str, version: str, runtime: RuntimeDep) -> dict[str, object]:
    """`/v2/models/{model}/stats` at the served version."""
    served_version(runtime, model, version)
    return await model_statistics(model, runtime)


@infer_router.get(VERSIONED, responses=errors(401, 404, 503))
async def version_metadata(model: str, version: str, runtime: RuntimeDep) -> dict[str, object]:
    """`/v2/models/{model}` at the served version."""
    served_version(runtime, model, version)
    return await model_metadata(model, runtime)


@infer_router.get(VERSIONED + "/config", responses=errors(401, 404, 503))
async def version_config(model: str, version: str, runtime: RuntimeDep) -> dict[str, object]:
    """`/v2/models/{model}/config` at the served version."""
    served_version(runtime, model, version)
    return await model_config(model, runtime)


@router.get(VERSIONED + "/ready", responses=errors(404, 503))
async def version_ready(model: str, version: str, runtime: RuntimeDep) -> Response:
    served_version(runtime, model, version)
    return await model_ready(model, runtime)


async def handle_infer(call: Call) -> Reply:
    """V2 infer: binary tails are views of the one body buffer; the response is joined once."""
    encoding = call.headers.get("content-encoding", "identity")
    if encoding != "identity":
        raise ApiError(415, f"Content-Encoding: {encoding} is not supported; send the body uncompressed")
    body, lease = await call.body(), call.hold.lease
    limit, api = call.runtime.settings.max_body_bytes, call.served.api
    header_length = call.headers.get(HEADER_LENGTH.lower())
    cheap = header_length is not None and ascii_count(header_length) and int(header_length) < JSON_SCAN_BYTES
    run = call.runtime.decoder.run
    with call.runtime.tracing.stage(call.outcome.span, "decode"):
        request = await run(len(body), from_v2, body, header_length, api, limit, lease, lease=lease, cheap=cheap)
    outputs, _ = await call.runtime.infer(call.served, request, call.outcome, call.hold)
    with call.runtime.tracing.stage(call.outcome.span, "encode"):
        content, json_bytes = to_v2(call.model, request, outputs, call.outcome.timing(), lease)
    if json_bytes is None:
        return Reply(content, "application/json", {})
    return Reply(content, "application/octet-stream", {HEADER_LENGTH: str(json_bytes)})
