"""The v1 and V2 wire codecs against numpy's own byte layout and hand-built bodies."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from service import codec
from service.dtypes import NUMPY_TO_V2
from service.errors import ApiError
from service.protocol.request import Params, Request
from service.protocol.v2 import from_v2, to_v2
from tests.helpers.parameters import Recorded


@pytest.mark.parametrize("dtype", ["float32", "float16", "uint8", "int64"])
@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_tensor_round_trip_is_little_endian_c_order(dtype, fmt):
    arr = (np.arange(24).reshape(2, 3, 4) * 3).astype(dtype)
    wire = codec.encode_tensor(arr, fmt)
    raw = wire["data"] if fmt == codec.MSGPACK else base64.b64decode(wire["data"])
    assert raw == arr.astype(np.dtype(dtype).newbyteorder("<")).tobytes(order="C")
    back = codec.decode_tensor("t", codec.load_body(codec.dump_body({"t": wire}, fmt), fmt)["t"], max_bytes=1 << 20)
    assert back.dtype == np.dtype(dtype) and np.array_equal(back, arr)


def test_declared_size_is_checked_before_any_allocation():
    with pytest.raises(ApiError) as err:
        codec.decode_tensor("x", {"dtype": "float32", "shape": [1 << 40, 1 << 40], "data": b""}, max_bytes=1 << 20)
    assert err.value.status == 413 and "x.shape" in err.value.message
    with pytest.raises(ApiError) as err:
        codec.decode_tensor("x", {"dtype": "float32", "shape": [2, 2], "data": b"\0" * 15}, max_bytes=1 << 20)
    assert err.value.status == 400 and "x.data" in err.value.message


def test_nested_lists_decode_as_float64_for_the_model_to_cast():
    arr = codec.decode_tensor("x", [[1, 2], [3, 4.5]], max_bytes=1 << 20)
    assert arr.dtype == np.float64 and arr.tolist() == [[1, 2], [3, 4.5]]


@pytest.mark.parametrize(
    "accept,expected",
    [
        (None, codec.JSON),
        ("application/msgpack", codec.MSGPACK),
        ("text/html, application/msgpack;q=0.9", codec.MSGPACK),
        ("*/*", codec.JSON),
    ],
)
def test_response_format_follows_accept_else_request(accept, expected):
    assert codec.response_format(accept, codec.JSON) == expected


def v2_body(inputs: list[tuple[str, np.ndarray, bool]], parameters: dict | None = None) -> tuple[bytes, str]:
    """A V2 request built by hand: JSON header, then the binary inputs in order."""
    specs, tails = [], []
    for name, arr, binary in inputs:
        spec = {"name": name, "shape": list(arr.shape), "datatype": NUMPY_TO_V2[arr.dtype.name]}
        if binary:
            spec["parameters"] = {"binary_data_size": arr.nbytes}
            tails.append(arr.tobytes())
        else:
            spec["data"] = arr.reshape(-1).tolist()
        specs.append(spec)
    head = json.dumps({"inputs": specs, "parameters": parameters or {}}).encode()
    return head + b"".join(tails), str(len(head))


def test_v2_request_mixes_binary_and_json_inputs():
    a, b = np.arange(6, dtype=np.float32).reshape(2, 3), np.arange(4, dtype=np.uint8).reshape(1, 4)
    body, length = v2_body(
        [("a", a, True), ("b", b, False)], {"lambda": 0.3, "binary_data_output": True, "priority": 1}
    )
    model = Recorded()
    req = from_v2(body, length, model, max_bytes=1 << 20)
    assert (
        np.array_equal(req.arrays["a"], a) and np.array_equal(req.arrays["b"], b) and req.arrays["b"].dtype == np.uint8
    )
    assert model.parameters == {"lambda": 0.3} and model.outputs is None  # Triton's own parameters taken out
    assert req.binary_default and req.binary == {} and req.priority == 1


@pytest.mark.parametrize(
    "mutate,status,text",
    [
        (lambda body, n: (body, str(len(body) + 1)), 400, "Inference-Header-Content-Length"),
        (lambda body, n: (body + b"\0", n), 400, "binary bytes after"),
        (lambda body, n: (body[:-1], n), 400, "binary_data_size"),
        (lambda body, n: (body.replace(b'"FP32"', b'"FP64"'), n), 422, "datatype"),
        (lambda body, n: (body.replace(b'"name": "b"', b'"name": "a"'), n), 400, "given twice"),
    ],
)
def test_v2_size_and_header_mismatches_are_4xx(mutate, status, text):
    body, length = v2_body([("a", np.zeros((2, 3), np.float32), True), ("b", np.zeros(2, np.float32), True)])
    body, length = mutate(body, length)
    with pytest.raises(ApiError) as err:
        from_v2(body, length, Recorded(), max_bytes=1 << 20)
    assert err.value.status == status and text in err.value.message


def test_v2_response_splits_on_the_header_length():
    req = Request({}, Params(), binary={"x": True, "y": False})
    x, y = np.arange(3, dtype=np.float32), np.array([7], dtype=np.int64)
    body, length = to_v2("wote", req, {"x": x, "y": y}, {"total_ms": 1.0})
    header = json.loads(body[:length])
    assert header["outputs"][0]["parameters"]["binary_data_size"] == 12 and header["outputs"][1]["data"] == [7]
    assert np.array_equal(np.frombuffer(body[length:], np.float32), x)
