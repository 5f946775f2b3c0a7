"""The Python client helps: a misspelt argument is refused before sending, float64 arrays are cast as the server
casts nested lists, every transport failure is a PredictError naming the URL and the cause, and the URL forms
`host:port` and `.../v1` reach the server."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from service.client import AsyncClient, Client, PredictError
from tests.helpers.net import free_socket
from tests.helpers.tiny import make_inputs


def never_sent(request: httpx.Request) -> httpx.Response:
    raise AssertionError(f"the client sent {request.url} although it should have refused first")


def test_a_misspelt_argument_is_refused_before_sending_naming_the_valid_ones(tiny):
    client = Client()
    client.http = httpx.Client(transport=httpx.MockTransport(never_sent))
    with pytest.raises(TypeError) as refused:
        client.predict("wote", **make_inputs(tiny.configs["wote"]), lamda=0.5)
    message = str(refused.value)
    assert "'lamda'" in message
    inputs = ("bev", "ego", "style", "history", "anchors", "scores", "semantic", "queries")
    assert all(name in message for name in inputs)
    assert all(name in message for name in ("lam", "cost_source", "outputs", "output_dtype"))


def test_float64_arrays_are_cast_as_the_server_casts_nested_lists(server, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=30)
    wide = {n: a.astype(np.float64) for n, a in inputs.items()}  # semantic too: integer-valued float64
    body = {"inputs": {n: a.tolist() for n, a in wide.items()}, "parameters": {"cost_source": "rule"}}
    as_lists = httpx.post(f"{server}/v1/models/wote/predict", json=body, timeout=30)
    assert as_lists.status_code == 200, as_lists.text
    with Client(server) as client:
        got = client.predict("wote", **wide, cost_source="rule")
    for name, want in as_lists.json()["outputs"].items():  # the server's own cast is the reference
        np.testing.assert_array_equal(got[name], np.asarray(want, dtype=got[name].dtype), err_msg=name)


def test_a_float64_semantic_that_is_not_a_class_id_is_refused_like_the_server_does(tiny):
    client = Client()
    client.http = httpx.Client(transport=httpx.MockTransport(never_sent))
    inputs = make_inputs(tiny.configs["wote"])
    with pytest.raises(ValueError, match="semantic: expected integers in \\[0, 255\\]"):
        client.predict("wote", **dict(inputs, semantic=inputs["semantic"] + 0.5))


def closed_port_url() -> tuple[str, object]:
    sock = free_socket()  # bound but never listening: a connection is refused
    url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    return url, sock


def test_a_refused_connection_is_a_predict_error_naming_the_url_and_the_cause(tiny):
    url, sock = closed_port_url()
    try:
        with Client(url, timeout=5) as client, pytest.raises(PredictError) as failed:
            client.predict("wote", **make_inputs(tiny.configs["wote"]))
    finally:
        sock.close()
    assert failed.value.status is None and f"{url}/v1/models/wote/predict" in str(failed.value)
    assert isinstance(failed.value.__cause__, httpx.ConnectError) and "ConnectError" in str(failed.value)


def test_the_async_client_wraps_transport_failures_too(tiny):
    url, sock = closed_port_url()

    async def call() -> None:
        async with AsyncClient(url, timeout=5) as client:
            await client.predict("wote", **make_inputs(tiny.configs["wote"]))

    try:
        with pytest.raises(PredictError, match="no answer"):
            asyncio.run(call())
    finally:
        sock.close()


@pytest.mark.parametrize("form", ["{host}", "{url}/", "{url}/v1", "{url}/v1/", "{host}/v1"])
def test_host_port_and_a_trailing_v1_reach_the_server(server, tiny, form):
    inputs = make_inputs(tiny.configs["resworld"], batch=1, seed=31)
    with Client(server) as plain, Client(form.format(url=server, host=server.removeprefix("http://"))) as other:
        want = plain.predict("resworld", **inputs, outputs=["waypoints"])
        assert other.url == server
        got = other.predict("resworld", **inputs, outputs=["waypoints"])
        np.testing.assert_array_equal(got["waypoints"], want["waypoints"])


@pytest.mark.parametrize("url", ["ftp://127.0.0.1:8000", "http://", ""])
def test_a_url_that_is_not_http_is_refused_at_construction_naming_it(url):
    with pytest.raises(ValueError, match="url: expected http://host:port"):
        Client(url)
