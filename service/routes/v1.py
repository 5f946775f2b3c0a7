"""`POST /v1/models/{model}/predict`: msgpack or JSON tensors in, the same (or Accept's) out.

Served by `service.fastpath` (`handle`); the FastAPI route declares it for the OpenAPI document.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Request, Response

from service import codec
from service.deps import V1_BODY, Authorized, decode_off_loop, decode_v1
from service.fastpath import Call, Reply, respond
from service.openapi import INFERENCE, V1_ANSWER, errors, v1_predict_body

router = APIRouter(tags=["v1"], dependencies=Authorized)


async def v1_arrays(call: Call) -> tuple[str, dict[str, np.ndarray], object]:
    """A v1 body -> (its format, its input arrays: views of the body or of shared memory, its raw parameters)."""
    fmt = codec.body_format(call.headers.get("content-type"))
    body, limit = await call.body(), call.runtime.settings.max_body_bytes
    lease = call.hold.lease
    arrays, parameters = await decode_off_loop(
        call.runtime.decoder, len(body), decode_v1, body, fmt, limit, lease, lease=lease
    )
    return fmt, arrays, parameters


async def handle(call: Call) -> Reply:
    """The lean v1 predict: the reply's batch_size is the request's own rows, not the engine call's."""
    fmt, arrays, parameters = await v1_arrays(call)
    out_fmt = codec.response_format(call.headers.get("accept"), fmt)
    parameters, tensors = codec.output_format(parameters, arrays)  # v1 only: V2 has its own encodings
    answer = await call.runtime.infer(call.served, arrays, parameters, call.outcome, call.hold)
    reply = {
        "model": call.model,
        "outputs": {n: codec.encode_tensor(a, out_fmt, tensors) for n, a in answer.outputs().items()},
        "batch_size": answer.samples,
        "timing": call.outcome.timing(),
    }
    return Reply(codec.dump_body(reply, out_fmt), out_fmt, {})


@router.post(
    "/v1/models/{model}/predict",
    response_class=Response,
    openapi_extra=v1_predict_body(V1_BODY),
    responses=V1_ANSWER | errors(*INFERENCE),
)
async def predict(model: str, request: Request) -> Response:
    """Run the model on the body's `inputs` with its `parameters`."""
    return await respond(request, handle, model)
