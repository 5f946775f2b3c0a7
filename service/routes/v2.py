"""The KServe V2 / Open Inference Protocol routes, so that `tritonclient.http` works unchanged."""
from __future__ import annotations

from importlib.metadata import version

from fastapi import APIRouter, Request, Response

from service import kserve
from service.deps import V2_BODY, Authorized, RuntimeDep, read_body
from service.errors import ApiError, overloaded

VERSION = version("plans")  # read once: no request touches the package metadata on disk
router = APIRouter(tags=["v2"])
infer_router = APIRouter(tags=["v2"], dependencies=Authorized)


@router.get("/v2")
async def server_metadata(runtime: RuntimeDep) -> dict[str, object]:
    """Server name, version and the protocol extensions served."""
    extensions = ["binary_tensor_data", "parameters"] + (["system_shared_memory"] if runtime.shm is not None else [])
    return {"name": "plans", "version": VERSION, "extensions": extensions}


@router.get("/v2/health/live")
async def live() -> Response:
    return Response(status_code=200)


@router.get("/v2/health/ready")
async def ready(runtime: RuntimeDep) -> Response:
    """200 once every model is loaded and warm; 503 before."""
    if not runtime.ready:
        raise overloaded("server: models are still loading")
    return Response(status_code=200)


@infer_router.get("/v2/models/{model}")
async def model_metadata(model: str, runtime: RuntimeDep) -> dict[str, object]:
    """Every input any cost source takes (lambda is a parameter) and every output."""
    api = runtime.served(model).api
    return {
        "name": model,
        "versions": ["1"],
        "platform": "onnxruntime_onnx",
        "inputs": [kserve.tensor_metadata(s) for s in api.input_specs().values()],
        "outputs": [kserve.tensor_metadata(s) for s in api.output_specs().values()],
        "parameters": {"cost_source": list(api.sources), "config": api.config},
    }


@router.get("/v2/models/{model}/ready")
async def model_ready(model: str, runtime: RuntimeDep) -> Response:
    runtime.served(model)
    return Response(status_code=200)


@infer_router.post("/v2/models/{model}/infer", response_class=Response, openapi_extra=V2_BODY)
async def infer(model: str, request: Request, runtime: RuntimeDep) -> Response:
    """Inputs as JSON data or binary tails; `lambda`, `cost_source`, `output_dtype` as request parameters."""
    with runtime.track(model) as outcome, runtime.lease() as lease:
        served = runtime.served(model)
        if request.headers.get("content-encoding", "identity") != "identity":
            raise ApiError(415, f"Content-Encoding: {request.headers['content-encoding']} is not supported; send the body uncompressed")
        body = await read_body(request, runtime.settings.max_body_bytes)
        parsed = kserve.parse_infer(body, request.headers.get(kserve.HEADER_LENGTH), runtime.settings.max_body_bytes, lease)
        parameters = dict(parsed.parameters)
        if parsed.outputs is not None:
            parameters["outputs"] = list(parsed.outputs)
        params, answer = await runtime.infer(served, parsed.arrays, parameters, outcome)
        arrays = served.api.encode(answer.arrays, params)
        content, header_length = kserve.build_infer_response(model, parsed, arrays, outcome.timing(), lease)
        headers = {"Server-Timing": outcome.server_timing()}
        if header_length is None:
            return Response(content, media_type="application/json", headers=headers)
        headers[kserve.HEADER_LENGTH] = str(header_length)
        return Response(content, media_type="application/octet-stream", headers=headers)


