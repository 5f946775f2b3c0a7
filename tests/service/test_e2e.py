"""End to end on a real uvicorn server: the Python client, JSON, tritonclient V2 (binary and JSON), render, metrics."""

from __future__ import annotations

import io

import httpx
import numpy as np
import tritonclient.http as triton
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

from service.client import Client, PredictError
from tests.helpers.reference import torch_reference
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body


def test_python_client_matches_torch_and_raises_on_error(server, tiny):
    inputs = make_inputs(tiny.configs["resworld"], batch=2, seed=20)
    with Client(server) as client:
        got = client.predict("resworld", **inputs, outputs=["waypoints"])
        try:
            client.predict("resworld", **{k: v for k, v in inputs.items() if k != "ego"})
        except PredictError as exc:
            refused = exc
    want = torch_reference(tiny.models["resworld"], "coupler", inputs)["waypoints"]
    np.testing.assert_allclose(got["waypoints"], want, atol=1e-4)
    assert refused.status == 400 and "inputs.ego" in refused.message


def test_json_over_http_with_server_timing(server, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=21)
    r = httpx.post(
        f"{server}/v1/models/wote/predict",
        json={
            "inputs": {n: a.tolist() for n, a in inputs.items()},
            "parameters": {"outputs": ["best_anchor"], "output_format": "base64"},
        },
    )
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert "total;dur=" in r.headers["server-timing"]
    feeds = dict(inputs, lam=np.ones(1, np.float32))
    want = torch_reference(tiny.models["wote"], "learned", feeds)["best_anchor"]
    assert r.json()["outputs"]["best_anchor"]["shape"] == [1]
    assert (
        np.frombuffer(__import__("base64").b64decode(r.json()["outputs"]["best_anchor"]["data"]), "<i8").tolist()
        == want.tolist()
    )


def triton_inputs(arrays: dict[str, np.ndarray], binary: bool) -> list[triton.InferInput]:
    out = []
    for name, arr in arrays.items():
        x = triton.InferInput(name, list(arr.shape), {"float32": "FP32", "uint8": "UINT8"}[arr.dtype.name])
        x.set_data_from_numpy(arr, binary_data=binary)
        out.append(x)
    return out


def test_tritonclient_health_metadata_and_infer_binary_and_json(server, tiny):
    client = triton.InferenceServerClient(server.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("wote")
    meta = client.get_model_metadata("wote")
    assert {"bev", "ego", "style", "history", "anchors", "scores", "semantic"} == {i["name"] for i in meta["inputs"]}
    assert {"name": "anchors", "datatype": "FP32", "shape": [-1, -1, 8, 2]} in meta["inputs"]
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=22)
    feeds = dict(inputs, lam=np.full(2, 0.5, np.float32))
    want = torch_reference(tiny.models["wote"], "residual", feeds)
    for binary in (True, False):
        outputs = [
            triton.InferRequestedOutput(n, binary_data=binary) for n in ("fused_scores", "best_anchor", "cost_map")
        ]
        result = client.infer(
            "wote",
            triton_inputs(inputs, binary),
            outputs=outputs,
            parameters={"cost_source": "residual", "lambda": 0.5},
        )
        for name in ("fused_scores", "best_anchor", "cost_map"):
            np.testing.assert_allclose(result.as_numpy(name), want[name], atol=1e-4, err_msg=f"{name} binary={binary}")
    default = client.infer("wote", triton_inputs(inputs, True))  # no outputs named: every default output, binary
    np.testing.assert_allclose(
        default.as_numpy("anchor_cost"),
        torch_reference(tiny.models["wote"], "learned", dict(inputs, lam=np.ones(2, np.float32)))["anchor_cost"],
        atol=1e-4,
    )
    client.close()


def test_tritonclient_sees_the_4xx_message(server, tiny):
    client = triton.InferenceServerClient(server.removeprefix("http://"))
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=23)
    inputs["ego"] = inputs["ego"][:1]
    try:
        client.infer("wote", triton_inputs(inputs, True))
        raise AssertionError("expected a refusal")
    except triton.InferenceServerException as exc:
        assert exc.status() == "422" and "inputs.ego" in exc.message()
    client.close()


def test_render_returns_a_png_of_four_panels(server, tiny):
    for model in ("wote", "resworld"):
        cfg = tiny.configs[model]
        r = httpx.post(
            f"{server}/v1/models/{model}/render",
            content=msgpack_body(make_inputs(cfg, batch=1, seed=24)),
            headers={"Content-Type": "application/msgpack"},
        )
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        img = Image.open(io.BytesIO(r.content))
        img.load()
        assert (
            img.format == "PNG" and img.width >= 512 and img.height >= 512
        )  # 2 x 2 panels of 256+ px (test_render.py)


def test_metrics_parse_and_count_requests_and_stats_summarize(server, tiny):
    with Client(server) as client:
        for seed in range(3):
            client.predict("wote", **make_inputs(tiny.configs["wote"], batch=2, seed=30 + seed))
    families = {f.name: f for f in text_string_to_metric_families(httpx.get(f"{server}/metrics").text)}
    for name in (
        "plans_request",
        "plans_inference_count",
        "plans_queue_duration_seconds",
        "plans_compute_duration_seconds",
        "plans_request_duration_seconds",
        "plans_batch_size",
        "plans_inflight_requests",
        "plans_inferences_per_second",
        "plans_cost_map_mean",
    ):
        assert name in families, name
    ok = [
        s
        for s in families["plans_request"].samples
        if s.name == "plans_request_total" and s.labels == {"model": "wote", "status": "200"}
    ]
    assert ok and ok[0].value >= 3
    channels = {s.labels["channel"] for s in families["plans_cost_map_mean"].samples if s.labels.get("model") == "wote"}
    assert channels == {"dynamic", "offroad", "static", "drivability"}
    stats = httpx.get(f"{server}/v1/stats").json()["wote"]
    assert stats["requests"] >= 3 and 0 < stats["p50_ms"] <= stats["p95_ms"] <= stats["p99_ms"]
    assert stats["provider"] == "CPUExecutionProvider" and stats["mean_batch_size"] >= 1
