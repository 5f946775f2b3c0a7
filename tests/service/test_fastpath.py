"""The lean inference endpoints: one body buffer, FastAPI bypassed on the three inference paths only, the
whole-app middlewares still in front of them, and the OpenAPI document still describing them."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service import asgi
from service.app import create_app
from service.errors import ApiError
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import msgpack_body, outputs_of, post, v2, v2_good

LEAN = {
    ("/v1/models/{model}/predict", "post"),
    ("/v1/models/{model}/render", "post"),
    ("/v2/models/{model}/infer", "post"),
}


def feed(*chunks: bytes):
    """An ASGI `receive` that yields the body in `chunks`."""
    messages = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]

    async def receive():
        return messages.pop(0)

    return receive


def read(chunks: tuple[bytes, ...], declared: str | None, limit: int = 1 << 20):
    return asyncio.run(asgi.read_body(feed(*chunks), declared, limit))


@pytest.mark.parametrize("declared", ["40", None], ids=["content-length", "chunked"])
def test_body_in_chunks_is_read_into_one_buffer_equal_to_their_join(declared):
    chunks = (b"a" * 10, b"b" * 25, b"c" * 5)
    body = read(chunks, declared)
    assert bytes(body) == b"".join(chunks) and len(body) == 40


def test_a_body_in_one_message_is_kept_as_it_came():
    chunk = b"x" * 100
    assert read((chunk,), "100") is chunk  # no copy


def test_a_body_over_the_limit_is_refused_413_declared_or_streamed():
    with pytest.raises(ApiError) as declared:
        asyncio.run(asgi.read_body(feed(), "2000", 1000))  # refused before any receive()
    with pytest.raises(ApiError) as streamed:
        read((b"x" * 600, b"x" * 600), None, 1000)
    assert declared.value.status == streamed.value.status == 413
    assert declared.value.message.startswith("body:") and streamed.value.message.startswith("body:")


@pytest.fixture(scope="module")
def lean(tiny):
    with TestClient(create_app(make_settings(tiny, models=["wote"], api_token="a-token-of-24-characters"))) as c:
        yield c


AUTH = {"Authorization": "Bearer a-token-of-24-characters"}


def test_inference_paths_bypass_fastapi_and_the_rest_reaches_it(lean, tiny, monkeypatch):
    reached = []
    router = lean.app.router
    real = router.__call__

    async def spy(scope, receive, send):
        reached.append(scope["path"])
        await real(scope, receive, send)

    monkeypatch.setattr(type(router), "__call__", lambda self, *a: spy(*a))
    x = make_inputs(tiny.configs["wote"], batch=1, seed=3)
    ok = lean.post(
        "/v1/models/wote/predict", content=msgpack_body(x), headers={"Content-Type": "application/msgpack", **AUTH}
    )
    wrong_method = lean.get("/v1/models/wote/predict", headers=AUTH)
    ready = lean.get("/v2/health/ready")
    assert ok.status_code == 200 and "server-timing" in ok.headers
    assert wrong_method.status_code == 405 and wrong_method.headers["allow"] == "POST" and ready.status_code == 200
    assert reached == ["/v2/health/ready"]  # neither the POST nor the GET of predict reached FastAPI's router


def test_lean_errors_are_json_with_the_same_status_and_headers(lean, tiny):
    x = make_inputs(tiny.configs["wote"], batch=1, seed=4)
    body, msgpack_type = msgpack_body(x), {"Content-Type": "application/msgpack"}
    no_token = lean.post("/v1/models/wote/predict", content=body, headers=msgpack_type)
    unknown = lean.post("/v1/models/nope/predict", content=body, headers={**msgpack_type, **AUTH})
    v2_unknown = lean.post("/v2/models/nope/infer", content=b"{}", headers={"Content-Type": "application/json", **AUTH})
    assert no_token.status_code == 401 and no_token.headers["www-authenticate"] == "Bearer"
    assert no_token.json()["error"].startswith("Authorization:")
    assert unknown.status_code == v2_unknown.status_code == 404 and unknown.json()["error"].startswith("model:")


def test_draining_refuses_the_lean_routes_too(tiny):
    with TestClient(create_app(make_settings(tiny, models=["wote"]))) as client:
        client.app.state.drain.draining = True
        r = post(client, "wote", make_inputs(tiny.configs["wote"], batch=1))
        client.app.state.drain.draining = False
        after = post(client, "wote", make_inputs(tiny.configs["wote"], batch=1))
    assert r.status_code == 503 and "draining" in r.json()["error"]
    assert np.asarray(outputs_of(after)["fused_scores"]).shape == (1, 16)


def test_the_openapi_document_still_describes_the_lean_routes(lean):
    paths = lean.get("/openapi.json").json()["paths"]
    declared = {(p, m) for p, ops in paths.items() for m in ops}
    assert LEAN <= declared
    assert "requestBody" in paths["/v1/models/{model}/predict"]["post"]


def test_the_documented_inference_operations_are_not_fastapi_routes(lean):
    """One path per route: FastAPI's router holds no inference path (the fast path is the only code that answers
    them), while the document describes all three."""
    mounted = {getattr(route, "path", "") for route in lean.app.routes}
    assert not {path for path, _ in LEAN} & mounted
    assert {path for path, _ in LEAN} <= set(lean.get("/openapi.json").json()["paths"])


def test_v2_priority_is_read_and_the_queue_gauge_exported(lean):
    """Triton's `priority` over the wire: 1 (the highest of the default 2 levels) and 3 (past them: the lowest)
    answer as a request without it; 1.5 is a 400 naming the parameter; the queue's gauge is exported, back at 0."""
    answers = {}
    for priority in (None, 1, 3, 1.5):
        top = {"parameters": {"priority": priority}} if priority is not None else {}
        body, headers = v2(v2_good(), **top)
        answers[priority] = lean.post("/v2/models/wote/infer", content=body, headers={**headers, **AUTH})
    assert answers[None].status_code == answers[1].status_code == answers[3].status_code == 200
    assert answers[None].json()["outputs"] == answers[1].json()["outputs"] == answers[3].json()["outputs"]
    assert answers[1.5].status_code == 400 and answers[1.5].json()["error"].startswith("parameters.priority")
    metrics = lean.get("/metrics").text
    assert 'plans_queued_requests{model="wote"} 0.0' in metrics
