"""The lean inference endpoints: one body buffer, FastAPI bypassed on the three inference paths only, the
whole-app middlewares still in front of them, and the OpenAPI document still describing them."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service import fastpath
from service.app import create_app
from service.errors import ApiError
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import msgpack_body, outputs_of, post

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
    return asyncio.run(fastpath.read_body(feed(*chunks), declared, limit))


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
        asyncio.run(fastpath.read_body(feed(), "2000", 1000))  # refused before any receive()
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
    assert wrong_method.status_code == 405 and ready.status_code == 200
    assert reached == ["/v1/models/wote/predict", "/v2/health/ready"]  # the POST never reached FastAPI's router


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


def test_the_fastapi_declarations_answer_as_the_lean_path_does_when_reached(tiny):
    """Without FastPath in front, FastAPI's own routes run the same pipeline: same answers, same errors."""
    x = make_inputs(tiny.configs["wote"], batch=2, seed=9)
    answers = []
    for lean_in_front in (True, False):
        app = create_app(make_settings(tiny, models=["wote"]))
        if not lean_in_front:
            app.user_middleware = [m for m in app.user_middleware if m.cls is not fastpath.FastPath]
        with TestClient(app) as client:
            good, unknown = post(client, "wote", x), post(client, "nope", x)
            answers.append((outputs_of(good), unknown.status_code, unknown.json()))
    (lean, lean_status, lean_error), (declared, status, error) = answers
    np.testing.assert_array_equal(lean["fused_scores"], declared["fused_scores"])
    assert lean_status == status == 404 and lean_error == error
