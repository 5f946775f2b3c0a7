"""/docs and /redoc work offline; the OpenAPI document tells the truth: the real `{"error": ...}` model for every
status a route answers, response schemas, the bearer scheme exactly where the token is checked; no error echoes
a secret."""

from __future__ import annotations

import json
import re

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import TOKEN, msgpack_body

JSON = {"Content-Type": "application/json"}
REFERENCED = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)|url\s*:\s*["']([^"']+)""")


@pytest.fixture(scope="module")
def locked(tiny):
    with TestClient(create_app(make_settings(tiny, api_token=TOKEN, max_body_bytes=64 << 10))) as c:
        yield c


def operations(doc: dict) -> list[tuple[str, str, dict]]:
    return [(m, p, op) for p, ops in doc["paths"].items() for m, op in ops.items()]


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_doc_pages_reference_no_external_url_and_their_assets_are_served(client, page):
    html = client.get(page)
    assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
    urls = [a or b for a, b in REFERENCED.findall(html.text)]
    assert urls and not re.search(r"https?://|//[a-z]", html.text, re.I), urls  # nothing from a CDN or a font host
    for url in urls:
        r = client.get(url)
        assert r.status_code == 200 and len(r.content) > 0, url
    script = next(u for u in urls if u.endswith(".js"))
    assert ("SwaggerUIBundle" if page == "/docs" else "Redoc") in client.get(script).text  # the real library


def test_every_error_status_a_route_declares_is_the_real_error_model(client):
    doc = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in json.dumps(doc)  # FastAPI's {"detail": [...]} is never answered
    model = doc["components"]["schemas"]["ErrorBody"]
    assert model["required"] == ["error"] and model["properties"]["error"]["type"] == "string"
    for method, path, op in operations(doc):
        for status, response in op["responses"].items():
            if int(status) >= 400:
                ref = response["content"]["application/json"]["schema"]["$ref"]
                assert ref == "#/components/schemas/ErrorBody", (method, path, status)


def declared(doc: dict, method: str, path: str) -> set[int]:
    return {int(s) for s in doc["paths"][path][method]["responses"]}


def test_real_refusals_have_a_declared_status_and_the_declared_body(locked, tiny):
    doc = locked.app.openapi()
    auth = {"Authorization": f"Bearer {TOKEN}"}
    mp = {"Content-Type": "application/msgpack", **auth}
    inputs = make_inputs(tiny.configs["wote"])
    good, narrow_ego = msgpack_body(inputs), msgpack_body(dict(inputs, ego=inputs["ego"][:, :2]))
    v1, no_auth = "/v1/models/{model}/predict", {"Content-Type": "application/msgpack"}
    cases = [  # (method, path template, url, body, headers, the status it provokes)
        ("post", v1, "/v1/models/wote/predict", good, no_auth, 401),
        ("post", v1, "/v1/models/nope/predict", good, mp, 404),
        ("post", v1, "/v1/models/wote/predict", b"\xc1", mp, 400),
        ("post", v1, "/v1/models/wote/predict", b"\0" * (65 << 10), mp, 413),
        ("post", v1, "/v1/models/wote/predict", good, {"Content-Type": "text/plain", **auth}, 415),
        ("post", v1, "/v1/models/wote/predict", narrow_ego, mp, 422),
        ("post", "/v1/models/{model}/render", "/v1/models/nope/render", good, mp, 404),
        ("post", "/v2/models/{model}/infer", "/v2/models/wote/infer", b"{", {**JSON, **auth}, 400),
        ("get", "/v2/models/{model}", "/v2/models/nope", None, auth, 404),
        ("get", "/v2/models/{model}/ready", "/v2/models/nope/ready", None, {}, 404),
        ("get", "/v2/systemsharedmemory/status", "/v2/systemsharedmemory/status", None, auth, 400),
    ]
    for method, path, url, body, headers, status in cases:
        r = locked.request(method.upper(), url, content=body, headers=headers)
        assert r.status_code == status, (url, status, r.status_code, r.text)
        assert status in declared(doc, method, path), (method, path, status)
        assert set(r.json()) == {"error"} and isinstance(r.json()["error"], str), r.text


def test_tensor_answers_have_response_schemas(client):
    doc = client.get("/openapi.json").json()
    v1 = doc["paths"]["/v1/models/{model}/predict"]["post"]["responses"]["200"]["content"]
    for media in ("application/json", "application/msgpack"):
        schema = v1[media]["schema"]
        assert set(schema["required"]) == {"model", "outputs", "batch_size", "timing"}
        assert "oneOf" in schema["properties"]["outputs"]["additionalProperties"]
    v2 = doc["paths"]["/v2/models/{model}/infer"]["post"]["responses"]["200"]["content"]
    assert v2["application/json"]["schema"]["properties"]["outputs"]["type"] == "array"
    assert "image/png" in doc["paths"]["/v1/models/{model}/render"]["post"]["responses"]["200"]["content"]


def test_the_bearer_scheme_is_on_exactly_the_routes_that_answer_401(locked, client):
    doc = locked.app.openapi()
    assert doc["components"]["securitySchemes"]["bearer"] == {"type": "http", "scheme": "bearer"}
    for method, path, op in operations(doc):
        url = path.replace("{model}", "wote").replace("{name}", "r")
        refused = locked.request(method.upper(), url, content=b"{}", headers=JSON).status_code == 401
        assert ("security" in op) == refused, (method, path)
        assert (401 in declared(doc, method, path)) >= refused, (method, path)  # a 401 route declares it
    open_doc = client.get("/openapi.json").json()  # no token set: no scheme, no security requirement
    assert "securitySchemes" not in open_doc.get("components", {})
    assert not any("security" in op for _, _, op in operations(open_doc))


def test_no_error_answer_echoes_a_token(locked):
    wrong = "w" * len(TOKEN)
    for headers in ({"Authorization": f"Bearer {wrong}"}, {"Authorization": f"Basic {TOKEN}"}):
        r = locked.post("/v1/models/wote/predict", content=b"{}", headers={**JSON, **headers})
        assert r.status_code == 401 and TOKEN not in r.text and wrong not in r.text
