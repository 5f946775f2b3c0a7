"""The KServe V2 / Open Inference Protocol routes, so that `tritonclient.http` works unchanged."""

from __future__ import annotations

from importlib.metadata import version

from fastapi import APIRouter, Request, Response

from service import kserve
from service.deps import V2_BODY, Authorized, RuntimeDep, decode_off_loop
from service.errors import ApiError, overloaded
from service.fastpath import Call, Reply, respond
from service.openapi import INFERENCE, V2_ANSWER, errors

VERSION = version("plans")  # read once: no request touches the package metadata on disk
router = APIRouter(tags=["v2"])
infer_router = APIRouter(tags=["v2"], dependencies=Authorized)


@router.get("/v2", responses=errors(503))
async def server_metadata(runtime: RuntimeDep) -> dict[str, object]:
    """Server name, version and the protocol extensions served."""
    extensions = ["binary_tensor_data", "parameters"] + (["system_shared_memory"] if runtime.shm is not None else [])
    return {"name": "plans", "version": VERSION, "extensions": extensions}


@router.get("/v2/health/live")
async def live() -> Response:
    return Response(status_code=200)


@router.get("/v2/health/ready", responses=errors(503))
async def ready(runtime: RuntimeDep) -> Response:
    """200 once every model is loaded and warm; 503 before."""
    if not runtime.ready:
        raise overloaded("server: models are still loading")
    return Response(status_code=200)


@infer_router.get("/v2/models/{model}", responses=errors(401, 404, 503))
async def model_metadata(model: str, runtime: RuntimeDep) -> dict[str, object]:
    """Every input any cost source takes (lambda is a parameter) and every output; `parameters` names the cost
    sources, the preset's config and (a preset that fuses rewards) each source's `cost_calibration`."""
    api = runtime.served(model).api
    calibration = {"cost_calibration": api.calibration} if api.calibration else {}
    return {
        "name": model,
        "versions": ["1"],
        "platform": "onnxruntime_onnx",
        "inputs": [kserve.tensor_metadata(s) for s in api.input_specs().values()],
        "outputs": [kserve.tensor_metadata(s) for s in api.output_specs().values()],
        "parameters": {"cost_source": list(api.sources), "config": api.config, **calibration},
    }


@router.get("/v2/models/{model}/ready", responses=errors(404, 503))
async def model_ready(model: str, runtime: RuntimeDep) -> Response:
    runtime.served(model)
    return Response(status_code=200)


async def handle_infer(call: Call) -> Reply:
    """The lean V2 infer: binary tails are views of the one body buffer; the response is joined once."""
    encoding = call.headers.get("content-encoding", "identity")
    if encoding != "identity":
        raise ApiError(415, f"Content-Encoding: {encoding} is not supported; send the body uncompressed")
    body, limit = await call.body(), call.runtime.settings.max_body_bytes
    header_length, lease = call.headers.get(kserve.HEADER_LENGTH.lower()), call.hold.lease
    parsed = await decode_off_loop(
        call.runtime.decoder, len(body), kserve.parse_infer, body, header_length, limit, lease, lease=lease
    )
    call.outcome.request_id = parsed.id  # for the access line
    parameters = dict(parsed.parameters)
    if parsed.outputs is not None:
        parameters["outputs"] = list(parsed.outputs)
    answer = await call.runtime.infer(
        call.served, parsed.arrays, parameters, call.outcome, call.hold, timeout_s=parsed.timeout_s
    )
    content, json_bytes = kserve.build_infer_response(
        call.model, parsed, answer.outputs(), call.outcome.timing(), call.hold.lease
    )
    if json_bytes is None:
        return Reply(content, "application/json", {})
    return Reply(content, "application/octet-stream", {kserve.HEADER_LENGTH: str(json_bytes)})


@infer_router.post(
    "/v2/models/{model}/infer", response_class=Response, openapi_extra=V2_BODY, responses=V2_ANSWER | errors(*INFERENCE)
)
async def infer(model: str, request: Request) -> Response:
    """Inputs as JSON data or binary tails; `lambda`, `cost_source`, `output_dtype` as request parameters."""
    return await respond(request, handle_infer, model)
