"""`POST /v1/models/{model}/predict`: msgpack or JSON tensors in, the same (or Accept's) out."""
from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service import codec
from service.deps import V1_BODY, Authorized, RuntimeDep, read_v1_request

router = APIRouter(tags=["v1"], dependencies=Authorized)


@router.post("/v1/models/{model}/predict", response_class=Response, openapi_extra=V1_BODY)
async def predict(model: str, request: Request, runtime: RuntimeDep) -> Response:
    """Run the model on the body's `inputs` with its `parameters`."""
    with runtime.track(model) as outcome, runtime.lease() as lease:
        served = runtime.served(model)
        fmt, arrays, parameters = await read_v1_request(request, runtime, lease)
        out_fmt = codec.response_format(request.headers.get("accept"), fmt)
        params, answer = await runtime.infer(served, arrays, parameters, outcome)
        outputs = served.api.encode(answer.arrays, params)
        batch = next(iter(answer.arrays.values())).shape[0]
        reply = {
            "model": model,
            "outputs": {n: codec.encode_tensor(a, out_fmt) for n, a in outputs.items()},
            "batch_size": batch,
            "timing": outcome.timing(),
        }
        return Response(codec.dump_body(reply, out_fmt), media_type=out_fmt, headers={"Server-Timing": outcome.server_timing()})
