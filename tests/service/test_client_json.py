"""v1 JSON answers in kind: nested lists in, nested lists out; base64 tensors in, base64 out; `output_format`
chooses; V2 refuses it (its JSON answers are lists already)."""

from __future__ import annotations

import base64

import numpy as np
import pytest

from service import codec
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import outputs_of, post

NAMES = ("cost_map", "fused_scores", "best_anchor")


@pytest.fixture(scope="module")
def wote(client, tiny):
    """The inputs and the msgpack answer (the reference) of one wote request."""
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=40)
    return inputs, outputs_of(post(client, "wote", inputs, {"outputs": list(NAMES)}))


def ask(client, tensors: dict, **parameters):
    body = {"inputs": tensors, "parameters": {"outputs": list(NAMES), **parameters}}
    r = client.post("/v1/models/wote/predict", json=body)
    assert r.status_code == 200, r.text
    return r.json()["outputs"]


def test_nested_lists_in_give_nested_lists_out_equal_to_msgpack(client, wote):
    inputs, want = wote
    got = ask(client, {n: a.tolist() for n, a in inputs.items()})
    for name in NAMES:
        assert isinstance(got[name], list), name
        np.testing.assert_array_equal(np.array(got[name], dtype=want[name].dtype), want[name], err_msg=name)


def test_base64_in_gives_base64_out_unless_output_format_says_list(client, wote):
    inputs, want = wote
    tensors = {n: codec.encode_tensor(a, codec.JSON) for n, a in inputs.items()}
    mirrored = ask(client, tensors)
    listed = ask(client, tensors, output_format="list")
    for name in NAMES:
        t = mirrored[name]
        raw = np.frombuffer(base64.b64decode(t["data"]), np.dtype(t["dtype"]).newbyteorder("<")).reshape(t["shape"])
        np.testing.assert_array_equal(raw, want[name], err_msg=name)
        np.testing.assert_array_equal(np.array(listed[name], dtype=want[name].dtype), want[name], err_msg=name)


def test_output_format_base64_turns_lists_in_into_base64_out(client, wote):
    inputs, want = wote
    got = ask(client, {n: a.tolist() for n, a in inputs.items()}, output_format="base64")
    assert got["best_anchor"]["dtype"] == "int64"
    np.testing.assert_array_equal(codec.decode_outputs(got)["best_anchor"], want["best_anchor"])


@pytest.mark.parametrize("value", ["lists", 1, None])
def test_an_unknown_output_format_is_a_400_naming_the_parameter(client, wote, value):
    inputs, _ = wote
    r = client.post(
        "/v1/models/wote/predict",
        json={"inputs": {n: a.tolist() for n, a in inputs.items()}, "parameters": {"output_format": value}},
    )
    assert r.status_code == 400
    assert r.json()["error"].startswith("parameters.output_format: expected one of base64, list")


def test_v2_refuses_output_format_as_an_unknown_parameter(client, wote):
    inputs, _ = wote
    v2_types = {"float32": "FP32", "uint8": "UINT8"}
    body = {
        "inputs": [
            {"name": n, "datatype": v2_types[a.dtype.name], "shape": list(a.shape), "data": a.reshape(-1).tolist()}
            for n, a in inputs.items()
        ],
        "parameters": {"output_format": "list"},
    }
    r = client.post("/v2/models/wote/infer", json=body)
    assert r.status_code == 400 and "output_format" in r.json()["error"], r.text
