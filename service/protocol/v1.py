"""v1 predict and render: a msgpack or JSON body of `{"inputs": {name: tensor}, "parameters": {...}}` (service.codec
has the tensor codec, which the client shares), answered in the request's format or Accept's."""

from __future__ import annotations

from typing import Any

import numpy as np

from service import codec
from service.protocol.request import Parameters, Request
from service.shm import Lease


def from_v1(
    body: bytes | bytearray,
    media_type: str,
    accept: str | None,
    model: Parameters,
    max_bytes: int,
    lease: Lease | None = None,
    formats: bool = True,
) -> Request:
    """A v1 body -> its Request (tensors viewed in the body or read from shared memory through `lease`).

    `formats`: the body may carry predict's `output_format` parameter (render's answer is a PNG: it may not)."""
    inputs, parameters = codec.request_parts(codec.load_body(body, media_type))
    arrays = codec.decode_inputs(inputs, max_bytes, lease)  # no lease: a region named is a 400
    tensors = codec.BASE64
    if formats:
        parameters, tensors = codec.output_format(parameters, arrays)
    params = model.parse_parameters(parameters)
    return Request(arrays, params, media_type=codec.response_format(accept, media_type), tensor_format=tensors)


def to_v1(model: str, request: Request, outputs: dict[str, np.ndarray], samples: int, timing: dict) -> bytes:
    """The predict answer: the outputs in the request's media type, its own rows as batch_size, and the timing."""
    fmt = request.media_type
    reply: dict[str, Any] = {
        "model": model,
        "outputs": {n: codec.encode_tensor(a, fmt, request.tensor_format) for n, a in outputs.items()},
        "batch_size": samples,
        "timing": timing,
    }
    return codec.dump_body(reply, fmt)
