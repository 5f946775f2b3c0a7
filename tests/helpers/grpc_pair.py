"""The Open Inference Protocol over gRPC in tests: a real server with HTTP and gRPC, tritonclient calls on both."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import tritonclient.grpc as tg
import tritonclient.http as th
from tritonclient.utils import InferenceServerException

from tests.helpers.net import free_port, serve
from tests.helpers.tiny import make_settings

TOKEN = "grpc-token-for-the-tests"
AUTH = {"authorization": f"Bearer {TOKEN}"}
V2 = {"float32": "FP32", "float16": "FP16", "uint8": "UINT8", "int64": "INT64"}
# what each HTTP status must be over gRPC: written out here, not read from service.grpc.status
CODE_OF_HTTP = {
    "400": "INVALID_ARGUMENT",
    "401": "UNAUTHENTICATED",
    "404": "NOT_FOUND",
    "413": "RESOURCE_EXHAUSTED",
    "422": "INVALID_ARGUMENT",
    "503": "UNAVAILABLE",
    "504": "DEADLINE_EXCEEDED",
}


def auth() -> dict[str, str]:
    """The token's header, fresh each call: tritonclient.http adds its own headers to the dict it is given."""
    return dict(AUTH)


@contextmanager
def serve_both(tiny, **overrides: object) -> Iterator[tuple[str, str]]:
    """A real server with gRPC on a free loopback port: (HTTP host:port, gRPC host:port)."""
    port = free_port()
    with serve(make_settings(tiny, grpc_port=port, grpc_host="127.0.0.1", **overrides)) as url:
        yield url.removeprefix("http://"), f"127.0.0.1:{port}"


def tensors(module, arrays: dict[str, np.ndarray]) -> list:
    """tritonclient inputs (http or grpc) carrying `arrays` as raw/binary data."""
    out = []
    for name, arr in arrays.items():
        tensor = module.InferInput(name, list(arr.shape), V2[arr.dtype.name])
        tensor.set_data_from_numpy(arr)
        out.append(tensor)
    return out


def both_answers(pair, model: str, arrays: dict, parameters: dict, outputs: list[str]) -> tuple[dict, dict]:
    """The same call over HTTP (binary) and gRPC: {output: array} from each."""
    http, grpc_addr = pair
    h = th.InferenceServerClient(http).infer(
        model,
        tensors(th, arrays),
        parameters=parameters,
        headers=auth(),
        outputs=[th.InferRequestedOutput(n) for n in outputs],
    )
    g = tg.InferenceServerClient(grpc_addr).infer(
        model,
        tensors(tg, arrays),
        parameters=parameters,
        headers=auth(),
        outputs=[tg.InferRequestedOutput(n) for n in outputs],
    )
    return {n: h.as_numpy(n) for n in outputs}, {n: g.as_numpy(n) for n in outputs}


def grpc_failure(call) -> tuple[str, str]:
    """(gRPC code name, message) of a tritonclient.grpc call that must fail."""
    with pytest.raises(InferenceServerException) as info:
        call()
    return info.value.status().removeprefix("StatusCode."), info.value.message()


def http_failure(call) -> tuple[str, str]:
    with pytest.raises(InferenceServerException) as info:
        call()
    return info.value.status(), info.value.message()
