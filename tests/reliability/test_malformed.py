"""Malformed requests, the kinds `tests/service/test_bad_input.py` does not already cover: each gets its 4xx and a
JSON message naming the field, and the server keeps serving. Together the two tables hold every kind.

Already there (not repeated): not-msgpack, not-json, body-not-a-map (msgpack), unknown top-level key, no inputs,
missing/unknown input, wrong and unsupported dtype, shape/rank against the preset, batch mismatch across inputs,
anchor-count mismatch, data length, incomplete tensor map, negative dim, huge declared shape (product past
2**64 bytes), NaN, Inf, empty batch, batch over max, short history, unknown model, every bad parameter, content
type, bad base64, ragged and non-numeric lists, uint8 list out of range; token, body limit, anchors over max.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from tests.helpers.bad_requests import CASES
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import JSN, MSG, OCTET, good, js, mp, outputs_of, post, tensor, v2, v2_good, wire


def dup_msgpack(key: str) -> bytes:
    """A msgpack body whose `inputs` map names `key` twice (no Python dict can hold that, so built by hand)."""
    tensors = wire()
    first = msgpack.packb({key: tensors[key]}, use_bin_type=True)[1:]  # the one pair, without the map header
    rest = msgpack.packb(tensors, use_bin_type=True)[1:]
    return b"\x82\xa6inputs" + bytes([0x80 | (len(tensors) + 1)]) + first + rest + b"\xaaparameters\x80"


EGO = good("ego")  # (2, 3) float32
V2_LENGTH = "Inference-Header-Content-Length"
EGO_BIN = {"name": "ego", "shape": [2, 3], "datatype": "FP32", "parameters": {"binary_data_size": 24}}
V1 = [  # id, model, body, headers, status, text the message must contain
    ("json-body-array", "wote", b"[1, 2]", JSN, 400, "body"),
    ("json-body-string", "wote", b'"inputs"', JSN, 400, "body"),
    ("json-body-null", "wote", b"null", JSN, 400, "body"),
    ("msgpack-body-int", "wote", msgpack.packb(7), MSG, 400, "body"),
    ("empty-body", "wote", b"", MSG, 400, "body"),
    ("truncated-msgpack", "wote", mp()[:-40], MSG, 400, "body"),
    ("deeply-nested-json", "wote", b"[" * 100_000, JSN, 400, "body"),
    (
        "duplicated-input-json",
        "wote",
        b'{"inputs": {"ego": [[1, 2, 3]], "ego": [[4, 5, 6]]}}',
        JSN,
        400,
        "'ego' given twice",
    ),
    ("duplicated-input-msgpack", "wote", dup_msgpack("ego"), MSG, 400, "'ego' given twice"),
    (
        "duplicated-parameter",
        "wote",
        b'{"inputs": {}, "parameters": {"lambda": 1, "lambda": 2}}',
        JSN,
        400,
        "'lambda' given twice",
    ),
    ("inputs-not-a-map", "wote", mp([]), MSG, 400, "inputs"),
    ("tensor-not-a-map", "wote", mp(wire(ego="x")), MSG, 400, "inputs.ego"),
    (
        "data-wrong-type",
        "wote",
        mp(wire(ego={"dtype": "float32", "shape": [2, 3], "data": 5})),
        MSG,
        400,
        "inputs.ego.data",
    ),
    (
        "shape-not-a-list",
        "wote",
        mp(wire(ego={"dtype": "float32", "shape": "2,3", "data": EGO.tobytes()})),
        MSG,
        400,
        "inputs.ego.shape",
    ),
    ("rank-over-8", "wote", mp(wire(ego=tensor("float32", [1] * 9, b"\0" * 4))), MSG, 400, "inputs.ego.shape"),
    ("bool-dim", "wote", mp(wire(ego=tensor("float32", [True, 3], b"\0" * 12))), MSG, 400, "inputs.ego.shape"),
    (
        "float-dim",
        "wote",
        js({"inputs": {"ego": {"dtype": "float32", "shape": [2.0, 3], "data": ""}}}),
        JSN,
        400,
        "inputs.ego.shape",
    ),
    ("zero-dim-in-fixed-axis", "wote", mp(wire(bev=tensor("float32", [2, 0, 16, 16], b""))), MSG, 422, "inputs.bev"),
    (
        "zero-dim-hides-overflow",
        "wote",
        mp(wire(ego=tensor("float32", [2**64 - 1, 0], b""))),
        MSG,
        413,
        "inputs.ego.shape",
    ),
    (
        "dims-product-past-int64",
        "wote",
        mp(wire(ego=tensor("uint8", [2**32, 2**32, 2**32], b""))),
        MSG,
        413,
        "inputs.ego.shape",
    ),
    (
        "dtype-not-a-string",
        "wote",
        mp(wire(ego=tensor(["float32"], [2, 3], EGO.tobytes()))),
        MSG,
        422,
        "inputs.ego.dtype",
    ),
    ("big-endian-dtype", "wote", mp(wire(ego=tensor(">f4", [2, 3], EGO.tobytes()))), MSG, 422, "inputs.ego.dtype"),
    (
        "bytes-top-level-key",
        "wote",
        msgpack.packb({b"extra": 1, "inputs": wire()}, use_bin_type=True),
        MSG,
        400,
        "body.",
    ),
    ("parameters-not-a-map", "wote", mp(parameters=[1]), MSG, 400, "parameters"),
    (
        "bytes-parameter-key",
        "wote",
        msgpack.packb({"inputs": wire(), "parameters": {b"x": 1, "lambda": 1.0}}, use_bin_type=True),
        MSG,
        400,
        "parameters.b'x'",
    ),
    ("cost-source-unhashable", "wote", mp(parameters={"cost_source": []}), MSG, 400, "parameters.cost_source"),
    (
        "lambda-huge-int",
        "wote",
        b'{"inputs": {"ego": [[1, 2, 3]]}, "parameters": {"lambda": 1' + b"0" * 400 + b"}}",
        JSN,
        400,
        "parameters.lambda",
    ),
    (
        "lambda-nan",
        "wote",
        b'{"inputs": {"ego": [[1, 2, 3]]}, "parameters": {"lambda": NaN}}',
        JSN,
        400,
        "parameters.lambda",
    ),
    ("lambda-bool", "wote", mp(parameters={"lambda": True}), MSG, 400, "parameters.lambda"),
    ("outputs-empty", "wote", mp(parameters={"outputs": []}), MSG, 400, "parameters.outputs"),
    (
        "history-too-long",
        "wote",
        mp(wire(style=None, history=np.zeros((2, 257, 5), np.float32))),
        MSG,
        422,
        "inputs.history",
    ),
    (
        "semantic-too-small",
        "wote",
        mp(wire(semantic=np.zeros((2, 1, 32), np.uint8)), {"cost_source": "rule"}),
        MSG,
        422,
        "inputs.semantic",
    ),
    ("anchors-bad-last-dim", "wote", mp(wire(anchors=np.zeros((2, 16, 8, 4), np.float32))), MSG, 422, "inputs.anchors"),
    ("list-too-deep", "wote", js({"inputs": {"ego": [[[[[[[[[[1.0]]]]]]]]]]}}), JSN, 422, "inputs.ego"),
    ("list-of-bools", "wote", js({"inputs": {"ego": [[True, False, True]]}}), JSN, 422, "inputs.ego"),
    ("list-huge-int", "wote", b'{"inputs": {"ego": [[1' + b"0" * 30 + b", 2, 3]]}}", JSN, 422, "inputs.ego"),
    ("list-with-null", "wote", js({"inputs": {"ego": [[None, 2, 3]]}}), JSN, 422, "inputs.ego"),
    ("list-mixing-lists-and-numbers", "wote", js({"inputs": {"ego": [[1, 2, 3], 4]}}), JSN, 422, "inputs.ego"),
    ("msgpack-array-past-the-bound", "wote", mp(parameters={"outputs": ["fused_scores"] * 17}), MSG, 400, "body"),
    ("msgpack-map-past-the-bound", "wote", mp(wire() | {f"x{i}": 0 for i in range(20)}), MSG, 400, "body"),
    ("msgpack-ext-type", "wote", msgpack.packb({"inputs": msgpack.ExtType(1, b"x")}), MSG, 400, "body"),
    ("msgpack-too-many-containers", "wote", mp(parameters={"outputs": [[[]] * 16] * 16}), MSG, 400, "body"),
]
V2 = [
    ("v2-header-not-json", "wote", (b"{inputs", OCTET), 400, "body"),
    ("v2-header-not-object", "wote", (b"[1]", OCTET), 400, "body"),
    (
        "v2-header-length-not-a-number",
        "wote",
        v2(v2_good(), header_length="12a"),
        400,
        "Inference-Header-Content-Length",
    ),
    ("v2-header-length-past-body", "wote", v2(v2_good(), header_length=10**9), 400, "Inference-Header-Content-Length"),
    ("v2-inputs-empty", "wote", v2([]), 400, "inputs"),
    ("v2-input-without-name", "wote", v2([{"shape": [2, 3], "datatype": "FP32", "data": [0] * 6}]), 400, "inputs[0]"),
    ("v2-duplicated-input", "wote", v2(v2_good() + v2_good()[:1]), 400, "given twice"),
    (
        "v2-unsupported-datatype",
        "wote",
        v2(v2_good(ego={"shape": [2, 3], "datatype": "BYTES", "data": ["a"] * 6})),
        422,
        "inputs.ego.datatype",
    ),
    (
        "v2-datatype-unhashable",
        "wote",
        v2(v2_good(ego={"shape": [2, 3], "datatype": [], "data": [0] * 6})),
        422,
        "inputs.ego.datatype",
    ),
    (
        "v2-negative-dim",
        "wote",
        v2(v2_good(ego={"shape": [-2, 3], "datatype": "FP32", "data": [0] * 6})),
        400,
        "inputs.ego.shape",
    ),
    (
        "v2-huge-shape",
        "wote",
        v2(v2_good(ego={"shape": [2**40, 2**40], "datatype": "FP32", "data": [0] * 6})),
        413,
        "inputs.ego.shape",
    ),
    (
        "v2-data-count-mismatch",
        "wote",
        v2(v2_good(ego={"shape": [2, 3], "datatype": "FP32", "data": [0] * 5})),
        400,
        "inputs.ego.data",
    ),
    (
        "v2-data-not-numbers",
        "wote",
        v2(v2_good(ego={"shape": [2, 3], "datatype": "FP32", "data": ["a"] * 6})),
        422,
        "inputs.ego.data",
    ),
    ("v2-no-data-no-binary", "wote", v2(v2_good(ego={"shape": [2, 3], "datatype": "FP32"})), 400, "inputs.ego.data"),
    (
        "v2-binary-size-past-tail",
        "wote",
        v2(v2_good(ego=EGO_BIN), EGO.tobytes()[:16]),
        400,
        "inputs.ego.parameters.binary_data_size",
    ),
    (
        "v2-binary-size-short-of-shape",
        "wote",
        v2(v2_good(ego=EGO_BIN | {"parameters": {"binary_data_size": 20}}), EGO.tobytes()[:20]),
        400,
        "inputs.ego.data",
    ),
    (
        "v2-binary-size-negative",
        "wote",
        v2(v2_good(ego=EGO_BIN | {"parameters": {"binary_data_size": -24}}), EGO.tobytes()),
        400,
        "binary_data_size",
    ),
    ("v2-binary-bytes-left-over", "wote", v2(v2_good(ego=EGO_BIN), EGO.tobytes() + b"\0" * 8), 400, "body"),
    (
        "v2-binary-without-header-length",
        "wote",
        v2(v2_good(ego=EGO_BIN), EGO.tobytes(), header_length=None),
        400,
        "body",
    ),
    (
        "v2-mismatched-batch",
        "wote",
        v2(v2_good(ego={"shape": [3, 3], "datatype": "FP32", "data": [0] * 9})),
        422,
        "inputs.ego",
    ),
    (
        "v2-shared-memory-disabled",
        "wote",
        v2(
            v2_good(
                ego={
                    "shape": [2, 3],
                    "datatype": "FP32",
                    "parameters": {"shared_memory_region": "r", "shared_memory_byte_size": 24},
                }
            )
        ),
        400,
        "inputs.ego.parameters.shared_memory_region",
    ),
    (
        "v2-input-parameters-not-object",
        "wote",
        v2(v2_good(ego={"shape": [2, 3], "datatype": "FP32", "data": [0] * 6, "parameters": [1]})),
        400,
        "inputs.ego.parameters",
    ),
    ("v2-parameters-not-object", "wote", v2(v2_good(), parameters=[1]), 400, "parameters"),
    ("v2-unknown-parameter", "wote", v2(v2_good(), parameters={"lamda": 1}), 400, "parameters.lamda"),
    ("v2-outputs-not-a-list", "wote", v2(v2_good(), outputs={"name": "x"}), 400, "outputs"),
    (
        "v2-output-parameters-not-object",
        "wote",
        v2(v2_good(), outputs=[{"name": "fused_scores", "parameters": [1]}]),
        400,
        "outputs",
    ),
    ("v2-unknown-output", "wote", v2(v2_good(), outputs=[{"name": "waypoints"}]), 400, "parameters.outputs"),
    (
        "v2-nan",
        "wote",
        v2(v2_good(ego={"shape": [2, 3], "datatype": "FP32", "data": [0, 0, 0, 0, 0, float("nan")]})),
        422,
        "inputs.ego",
    ),
    ("v2-gzip", "wote", (v2(v2_good())[0], {**v2(v2_good())[1], "Content-Encoding": "gzip"}), 415, "Content-Encoding"),
    # str.isdigit takes a superscript two, int() does not; int() refuses past 4300 digits
    ("v2-header-length-superscript", "wote", (v2(v2_good())[0], {**OCTET, V2_LENGTH: b"\xb2"}), 400, V2_LENGTH),
    ("v2-header-length-5000-digits", "wote", v2(v2_good(), header_length="9" * 5000), 400, V2_LENGTH),
]


@pytest.mark.parametrize("model,body,headers,status,text", [c[1:] for c in V1], ids=[c[0] for c in V1])
def test_v1_bad_request_gets_its_4xx_naming_the_field(client, model, body, headers, status, text):
    r = client.post(f"/v1/models/{model}/predict", content=body, headers=headers)
    assert r.status_code == status, r.text[:300]
    assert r.headers["content-type"] == "application/json" and text in r.json()["error"], r.json()


@pytest.mark.parametrize("model,request_,status,text", [c[1:] for c in V2], ids=[c[0] for c in V2])
def test_v2_bad_request_gets_its_4xx_naming_the_field(client, model, request_, status, text):
    body, headers = request_
    r = client.post(f"/v2/models/{model}/infer", content=body, headers=headers)
    assert r.status_code == status, r.text[:300]
    assert r.headers["content-type"] == "application/json" and text in r.json()["error"], r.json()


def test_the_v2_table_starts_from_a_good_request(client):
    body, headers = v2(v2_good())
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == 200, r.text[:300]


def test_server_still_answers_after_every_malformed_request(client, tiny):
    for _, model, body, headers, _, _ in V1:
        client.post(f"/v1/models/{model}/predict", content=body, headers=headers)
    for _, model, (body, headers), _, _ in V2:
        client.post(f"/v2/models/{model}/infer", content=body, headers=headers)
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=12)
    assert outputs_of(post(client, "wote", inputs))["fused_scores"].shape == (1, 16)


def test_kinds_of_bad_input_counted():
    kinds = {c[0] for c in CASES} | {c[0] for c in V1} | {c[0] for c in V2}
    assert len(kinds) == len(CASES) + len(V1) + len(V2) >= 25  # no kind repeated across the two tables
