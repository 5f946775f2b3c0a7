"""Every malformed request gets the contract's 4xx and a JSON message naming the field; the server keeps serving."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.helpers.bad_requests import CASES
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import MSG, TOKEN, auth, mp, outputs_of, post, wire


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


@pytest.mark.parametrize(
    "headers",
    [MSG, auth("wrong-token-wrong-token"), {**MSG, "Authorization": TOKEN}],
    ids=["none", "wrong", "no-scheme"],
)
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
