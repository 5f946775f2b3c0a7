"""Every malformed request gets the contract's 4xx and a JSON message naming the field; the server keeps serving."""
from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service import codec
from service.app import create_app
from tests.service.conftest import TINY, make_inputs, make_settings, outputs_of, post

TOKEN = "s3cret-token-for-tests"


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
    body = {"inputs": wire() if tensors is None else tensors, **top}
    if parameters is not None:
        body["parameters"] = parameters
    return msgpack.packb(body, use_bin_type=True)


def good(name: str, model: str = "wote") -> np.ndarray:
    return make_inputs(TINY[model], batch=2)[name]


def tensor(dtype: str, shape: list, data: bytes) -> dict:
    return {"dtype": dtype, "shape": shape, "data": data}


def nan_at(name: str, value: float) -> np.ndarray:
    arr = good(name).copy()
    arr.flat[3] = value
    return arr


MSG = {"Content-Type": codec.MSGPACK}
JSN = {"Content-Type": codec.JSON}
CASES = [  # id, model, body, headers, status, text the message must contain
    ("not-msgpack", "wote", b"\xc1\xc1\xc1", MSG, 400, "body"),
    ("not-json", "wote", b"{inputs:", JSN, 400, "body"),
    ("body-not-a-map", "wote", msgpack.packb([1, 2]), MSG, 400, "body"),
    ("unknown-top-level-key", "wote", mp(extra=1), MSG, 400, "body.extra"),
    ("no-inputs", "wote", msgpack.packb({"parameters": {}}), MSG, 400, "inputs"),
    ("missing-input", "wote", mp(wire(ego=None)), MSG, 400, "inputs.ego"),
    ("missing-semantic-for-rule", "wote", mp(wire(semantic=None), {"cost_source": "rule"}), MSG, 400, "inputs.semantic"),
    ("no-style-no-history", "wote", mp(wire(style=None)), MSG, 400, "inputs.style"),
    ("unknown-input", "wote", mp(wire(foo=good("ego"))), MSG, 400, "inputs.foo"),
    ("wrong-dtype", "wote", mp(wire(ego=good("ego").astype(np.int64))), MSG, 422, "inputs.ego.dtype"),
    ("unsupported-dtype", "wote", mp(wire(ego=tensor("complex64", [2, 3], b"\0" * 48))), MSG, 422, "inputs.ego.dtype"),
    ("float16-not-bev", "wote", mp(wire(ego=good("ego").astype(np.float16))), MSG, 422, "inputs.ego.dtype"),
    ("shape-vs-preset", "wote", mp(wire(bev=np.zeros((2, 7, 16, 16), np.float32))), MSG, 422, "inputs.bev"),
    ("rank-vs-preset", "wote", mp(wire(ego=np.zeros((2, 3, 1), np.float32))), MSG, 422, "inputs.ego"),
    ("batch-mismatch", "wote", mp(wire(ego=np.zeros((3, 3), np.float32))), MSG, 422, "inputs.ego"),
    ("anchor-count-mismatch", "wote", mp(wire(scores=np.zeros((2, 5), np.float32))), MSG, 422, "inputs.scores"),
    ("data-length", "wote", mp(wire(ego=tensor("float32", [2, 3], b"\0" * 20))), MSG, 400, "inputs.ego.data"),
    ("tensor-map-incomplete", "wote", mp(wire(ego={"dtype": "float32", "shape": [2, 3]})), MSG, 400, "inputs.ego"),
    ("negative-dim", "wote", mp(wire(ego=tensor("float32", [2, -3], b""))), MSG, 400, "inputs.ego.shape"),
    ("huge-declared-shape", "wote", mp(wire(bev=tensor("float32", [1 << 20, 1 << 20, 1 << 20, 8], b"\0"))), MSG, 413, "inputs.bev.shape"),
    ("nan", "wote", mp(wire(ego=nan_at("ego", np.nan))), MSG, 422, "inputs.ego"),
    ("inf", "wote", mp(wire(bev=nan_at("bev", np.inf))), MSG, 422, "inputs.bev"),
    ("empty-batch", "wote", mp({n: codec.encode_tensor(a[:0], codec.MSGPACK) for n, a in make_inputs(TINY["wote"]).items()}), MSG, 422, "empty batch"),
    ("batch-over-max", "wote", mp({n: codec.encode_tensor(np.repeat(a[:1], 33, 0), codec.MSGPACK) for n, a in make_inputs(TINY["wote"]).items()}), MSG, 422, "max_batch_size"),
    ("history-too-short", "wote", mp(wire(style=None, history=np.zeros((2, 1, 5), np.float32))), MSG, 422, "inputs.history"),
    ("unknown-model", "nope", mp(), MSG, 404, "model"),
    ("unknown-cost-source", "wote", mp(parameters={"cost_source": "magic"}), MSG, 400, "parameters.cost_source"),
    ("resworld-rule", "resworld", mp(wire("resworld"), {"cost_source": "rule"}), MSG, 400, "parameters.cost_source"),
    ("resworld-lambda", "resworld", mp(wire("resworld"), {"lambda": 0.5}), MSG, 400, "parameters.lambda"),
    ("unknown-parameter", "wote", mp(parameters={"lamda": 1.0}), MSG, 400, "parameters.lamda"),
    ("bad-lambda", "wote", mp(parameters={"lambda": "x"}), MSG, 400, "parameters.lambda"),
    ("unknown-output", "wote", mp(parameters={"outputs": ["waypoints"]}), MSG, 400, "parameters.outputs"),
    ("bad-output-dtype", "wote", mp(parameters={"output_dtype": "float64"}), MSG, 400, "parameters.output_dtype"),
    ("content-type", "wote", mp(), {"Content-Type": "text/plain"}, 415, "Content-Type"),
    ("no-content-type", "wote", mp(), {}, 415, "Content-Type"),
    ("bad-base64", "wote", json.dumps({"inputs": {"ego": {"dtype": "float32", "shape": [2, 3], "data": "@@@"}}}).encode(), JSN, 400, "inputs.ego.data"),
    ("ragged-list", "wote", json.dumps({"inputs": {"ego": [[1, 2, 3], [1, 2]]}}).encode(), JSN, 422, "inputs.ego"),
    ("list-of-strings", "wote", json.dumps({"inputs": {"ego": [["a", "b", "c"]]}}).encode(), JSN, 422, "inputs.ego"),
    ("semantic-list-out-of-range", "wote", json.dumps({"inputs": {**{n: a.tolist() for n, a in make_inputs(TINY["wote"]).items()}, "semantic": np.full((2, 24, 32), 300).tolist()}, "parameters": {"cost_source": "rule"}}).encode(), JSN, 422, "inputs.semantic"),
]


@pytest.mark.parametrize("model,body,headers,status,text", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_request_gets_its_4xx_naming_the_field(client, model, body, headers, status, text):
    r = client.post(f"/v1/models/{model}/predict", content=body, headers=headers)
    assert r.status_code == status, r.text[:300]
    assert r.headers["content-type"] == "application/json"
    assert text in r.json()["error"]


def test_server_still_answers_after_every_bad_request(client, tiny):
    for _, model, body, headers, _, _ in CASES:
        client.post(f"/v1/models/{model}/predict", content=body, headers=headers)
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=11)
    assert outputs_of(post(client, "wote", inputs))["fused_scores"].shape == (1, 16)


@pytest.fixture(scope="module")
def strict_client(tiny):
    """An app with a token, a 64 KiB body limit and at most 20 anchors."""
    with TestClient(create_app(make_settings(tiny, api_token=TOKEN, max_body_bytes=64 << 10, max_anchors=20))) as c:
        yield c


def auth(token: str = TOKEN) -> dict[str, str]:
    return {**MSG, "Authorization": f"Bearer {token}"}


@pytest.mark.parametrize("headers", [MSG, auth("wrong-token-wrong-token"), {**MSG, "Authorization": TOKEN}], ids=["none", "wrong", "no-scheme"])
def test_missing_or_wrong_token_is_401(strict_client, headers):
    r = strict_client.post("/v1/models/wote/predict", content=mp(), headers=headers)
    assert r.status_code == 401 and "Authorization" in r.json()["error"]
    assert strict_client.post("/v2/models/wote/infer", content=b"{}", headers=headers).status_code == 401


def test_right_token_is_served_and_health_needs_none(strict_client):
    assert strict_client.post("/v1/models/wote/predict", content=mp(), headers=auth()).status_code == 200
    assert strict_client.get("/v2/health/ready").status_code == 200


def test_body_over_limit_is_413_before_decoding(strict_client):
    r = strict_client.post("/v1/models/wote/predict", content=b"\0" * (65 << 10), headers=auth())
    assert r.status_code == 413 and "max_body_bytes" in r.json()["error"]


def test_too_many_anchors_is_422(strict_client):
    a = np.zeros((2, 21, 8, 2), np.float32)
    r = strict_client.post("/v1/models/wote/predict", content=mp(wire(anchors=a, scores=None)), headers=auth())
    assert r.status_code == 422 and "inputs.anchors" in r.json()["error"]
