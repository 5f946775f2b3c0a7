"""Request bodies and headers on the wire: v1 msgpack/JSON, V2 (JSON header + binary tail), and the bearer token."""

from __future__ import annotations

import json

import msgpack
import numpy as np
from fastapi.testclient import TestClient

from service import codec
from tests.helpers.tiny import TINY, make_inputs

MSG = {"Content-Type": codec.MSGPACK}
JSN = {"Content-Type": codec.JSON}
OCTET = {"Content-Type": "application/octet-stream"}
TOKEN = "s3cret-token-for-tests"


def auth(token: str = TOKEN) -> dict[str, str]:
    """msgpack headers carrying `token` as a bearer token."""
    return {**MSG, "Authorization": f"Bearer {token}"}


def msgpack_body(inputs: dict[str, np.ndarray], parameters: dict | None = None) -> bytes:
    """A v1 msgpack request body."""
    tensors = {n: codec.encode_tensor(a, codec.MSGPACK) for n, a in inputs.items()}
    return msgpack.packb({"inputs": tensors, "parameters": parameters or {}}, use_bin_type=True)


def post(
    client: TestClient,
    model: str,
    inputs: dict[str, np.ndarray],
    parameters: dict | None = None,
    route: str = "predict",
):
    """POST a msgpack request with the TestClient."""
    return client.post(f"/v1/models/{model}/{route}", content=msgpack_body(inputs, parameters), headers=dict(MSG))


def outputs_of(response) -> dict[str, np.ndarray]:
    """The arrays of a successful v1 response (msgpack or JSON)."""
    assert response.status_code == 200, response.text
    body = msgpack.unpackb(response.content) if response.headers["content-type"] == codec.MSGPACK else response.json()
    return codec.decode_outputs(body["outputs"])


def good(name: str, model: str = "wote") -> np.ndarray:
    """One input of a good batch-2 request."""
    return make_inputs(TINY[model], batch=2)[name]


def tensor(dtype: str, shape: list, data: bytes) -> dict:
    """A v1 wire tensor map, written by hand so that it may be wrong."""
    return {"dtype": dtype, "shape": shape, "data": data}


def wire(model: str = "wote", **changes) -> dict:
    """Wire tensors of a good batch-2 request, with `changes` (name -> array, wire dict, or None to drop)."""
    tensors = {n: codec.encode_tensor(a, codec.MSGPACK) for n, a in make_inputs(TINY[model], batch=2).items()}
    for name, value in changes.items():
        if value is None:
            tensors.pop(name)
        else:
            tensors[name] = codec.encode_tensor(value, codec.MSGPACK) if isinstance(value, np.ndarray) else value
    return tensors


def mp(tensors: dict | None = None, parameters: dict | None = None, **top) -> bytes:
    """A v1 msgpack body of `tensors` (a good request's by default), `parameters` and any other top-level keys."""
    body = {"inputs": wire() if tensors is None else tensors, **top}
    if parameters is not None:
        body["parameters"] = parameters
    return msgpack.packb(body, use_bin_type=True)


def js(obj: object) -> bytes:
    return json.dumps(obj).encode()


def v2(specs: list, tail: bytes = b"", header_length: int | str | None = "auto", **top) -> tuple[bytes, dict]:
    """A V2 body (JSON header + binary tail) and its headers."""
    head = js({"inputs": specs, **top})
    headers = dict(OCTET)
    if header_length == "auto":
        header_length = len(head)
    if header_length is not None:
        headers["Inference-Header-Content-Length"] = str(header_length)
    return head + tail, headers


def v2_good(model: str = "wote", **changes) -> list[dict]:
    """The V2 specs (JSON data) of a good batch-2 request, with `changes` (name -> spec dict, or None to drop)."""
    datatype = {"float32": "FP32", "uint8": "UINT8"}
    specs = {
        n: {"name": n, "shape": list(a.shape), "datatype": datatype[a.dtype.name], "data": a.reshape(-1).tolist()}
        for n, a in make_inputs(TINY[model], batch=2).items()
    }
    for name, spec in changes.items():
        if spec is None:
            specs.pop(name)
        else:
            specs[name] = {"name": name, **spec}
    return list(specs.values())
