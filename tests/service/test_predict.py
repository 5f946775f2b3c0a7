"""v1 predict answers equal the torch graphs they were exported from, in every wire form and parameter."""

from __future__ import annotations

import numpy as np
import pytest

from service import codec
from tests.helpers.reference import torch_reference
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import outputs_of, post

ATOL = 1e-4
SCORER_OUTPUTS = ("cost_map", "anchor_cost", "fused_scores", "best_anchor")


def wote_reference(tiny, inputs, source="learned", lam=1.0):
    feeds = dict(inputs, lam=np.full(len(inputs["ego"]), lam, np.float32))
    if "style" not in feeds:
        feeds["style"] = torch_reference(tiny.models["wote"], "style", inputs)["style"]
    return torch_reference(tiny.models["wote"], source, feeds)


@pytest.mark.parametrize("source", ["learned", "rule", "residual"])
def test_wote_sources_match_torch(client, tiny, source):
    inputs = make_inputs(tiny.configs["wote"], batch=3, seed=1)
    got = outputs_of(post(client, "wote", inputs, {"cost_source": source, "lambda": 0.7}))
    want = wote_reference(tiny, inputs, source, lam=0.7)
    assert set(got) == set(SCORER_OUTPUTS)  # default: all but cost_logits
    for name in SCORER_OUTPUTS:
        np.testing.assert_allclose(got[name], want[name], atol=ATOL, err_msg=name)


def test_style_from_history_matches_torch_style_graph(client, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=2, history=True)
    got = outputs_of(post(client, "wote", inputs))
    np.testing.assert_allclose(got["fused_scores"], wote_reference(tiny, inputs)["fused_scores"], atol=ATOL)


def test_resworld_gru_style_from_history_matches_torch(client, tiny):
    inputs = make_inputs(tiny.configs["resworld"], batch=2, seed=3, history=True)
    got = outputs_of(post(client, "resworld", inputs, {"outputs": ["waypoints", "prior_queries", "cost_logits"]}))
    style = torch_reference(tiny.models["resworld"], "style", inputs)["style"]
    want = torch_reference(tiny.models["resworld"], "coupler", dict(inputs, style=style))
    assert list(got) == ["waypoints", "prior_queries", "cost_logits"]
    for name in got:
        np.testing.assert_allclose(got[name], want[name], atol=ATOL, err_msg=name)


def test_omitted_scores_are_zeros_and_heading_is_ignored(client, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=4)
    explicit = dict(inputs, scores=np.zeros_like(inputs["scores"]))
    headed = dict(
        inputs,
        anchors=np.concatenate([inputs["anchors"], np.full(inputs["anchors"].shape[:-1] + (1,), 2.5, np.float32)], -1),
    )
    del headed["scores"]
    a = outputs_of(post(client, "wote", explicit))
    b = outputs_of(post(client, "wote", headed))
    np.testing.assert_array_equal(a["fused_scores"], b["fused_scores"])
    np.testing.assert_allclose(a["fused_scores"], wote_reference(tiny, explicit)["fused_scores"], atol=ATOL)


def test_float16_bev_equals_its_float32_cast(client, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=5)
    half = inputs["bev"].astype(np.float16)
    a = outputs_of(post(client, "wote", dict(inputs, bev=half)))
    b = outputs_of(post(client, "wote", dict(inputs, bev=half.astype(np.float32))))
    np.testing.assert_array_equal(a["cost_map"], b["cost_map"])


def test_output_dtype_float16_rounds_float_outputs_only(client, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=6)
    full = outputs_of(post(client, "wote", inputs))
    half = outputs_of(post(client, "wote", inputs, {"output_dtype": "float16"}))
    assert half["cost_map"].dtype == np.float16 and half["best_anchor"].dtype == np.int64
    np.testing.assert_array_equal(half["cost_map"], full["cost_map"].astype(np.float16))
    np.testing.assert_array_equal(half["best_anchor"], full["best_anchor"])


def test_json_base64_nested_lists_and_accept_match_msgpack(client, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=7)
    want = outputs_of(post(client, "wote", inputs))
    as_base64 = {n: codec.encode_tensor(a, codec.JSON) for n, a in inputs.items()}
    as_lists = {n: a.tolist() for n, a in inputs.items()}
    for tensors in (as_base64, as_lists):
        r = client.post("/v1/models/wote/predict", json={"inputs": tensors})
        assert r.headers["content-type"] == codec.JSON
        got = outputs_of(r)
        np.testing.assert_allclose(got["fused_scores"], want["fused_scores"], atol=1e-6)
    r = client.post("/v1/models/wote/predict", json={"inputs": as_base64}, headers={"Accept": codec.MSGPACK})
    assert r.headers["content-type"] == codec.MSGPACK
    np.testing.assert_array_equal(outputs_of(r)["fused_scores"], want["fused_scores"])


def test_response_carries_batch_size_timing_and_server_timing(client, tiny):
    import msgpack

    r = post(client, "wote", make_inputs(tiny.configs["wote"], batch=3, seed=8))
    body = msgpack.unpackb(r.content)
    assert body["model"] == "wote" and body["batch_size"] == 3
    t = body["timing"]
    assert 0 <= t["queue_ms"] <= t["total_ms"] and 0 < t["compute_ms"] <= t["total_ms"]
    assert r.headers["server-timing"].startswith("queue;dur=")
