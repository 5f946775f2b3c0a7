"""`POST /v1/models/{model}/predict`: msgpack or JSON tensors in, the same (or Accept's) out.

Served by `service.fastpath`; its OpenAPI entry is `service.openapi.INFERENCE_PATHS`.
"""

from __future__ import annotations

from service import codec
from service.fastpath import Call, Reply
from service.protocol.request import Request
from service.protocol.v1 import from_v1, to_v1


async def v1_request(call: Call, formats: bool = True) -> Request:
    """The call's v1 body -> its Request (arrays: views of the body or of shared memory), decoded in the pool."""
    media_type = codec.body_format(call.headers.get("content-type"))
    body, lease = await call.body(), call.hold.lease
    limit, api = call.runtime.settings.max_body_bytes, call.served.api
    accept = call.headers.get("accept")
    cheap = media_type == codec.MSGPACK  # tensors as bin: the decode views the body
    with call.runtime.tracing.stage(call.outcome.span, "decode"):
        return await call.runtime.decoder.run(
            len(body), from_v1, body, media_type, accept, api, limit, lease, formats, lease=lease, cheap=cheap
        )


async def handle(call: Call) -> Reply:
    """v1 predict: the reply's batch_size is the request's own rows, not the engine call's."""
    request = await v1_request(call)
    outputs, samples = await call.runtime.infer(call.served, request, call.outcome, call.hold)
    with call.runtime.tracing.stage(call.outcome.span, "encode"):
        content = to_v1(call.model, request, outputs, samples, call.outcome.timing())
    return Reply(content, request.media_type, {})
