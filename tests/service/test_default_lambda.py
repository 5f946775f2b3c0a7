"""The contract's defaults: a request without `lambda` is fused at its cost source's validated `default_lambda` (1.0
for a graph that records none), `anchor_cost` is the calibrated `c`, the model metadata publishes the graphs'
`cost_calibration`, and a request file's parameters carry the wire name `lambda` that every client takes."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import tritonclient.http as triton
from fastapi.testclient import TestClient
from tritonclient.utils import np_to_triton_dtype

from export.cli import quiet
from export.onnx_export import export_preset
from model.calibration import SourceCalibration, set_calibration
from model.contract import COST_SOURCES, META_CALIBRATION
from model.presets import PlanS
from service.app import create_app
from service.client import Client, load_request, read_response
from service.serving import serving_api
from tests.helpers.reference import torch_reference
from tests.helpers.tiny import TINY, make_inputs, make_settings
from tests.helpers.wire import MSG, msgpack_body

FITTED = {  # float32-exact, and no default_lambda of 1: a request that fell back to the contract's 1.0 would show
    "learned": SourceCalibration(1.5, -0.5, 2.5),
    "rule": SourceCalibration(0.5, 1.0, 4.0),
    "residual": SourceCalibration(0.75, 0.25, 0.5),
}
EPS = 1e-6


def fused_reference(scores: np.ndarray, cost: np.ndarray, lam: float) -> np.ndarray:
    """r + lambda * max(-softplus(c), log eps) in float64, from the served anchor cost."""
    c = cost.astype(np.float64)
    return scores.astype(np.float64) + lam * np.maximum(-np.logaddexp(0.0, c), math.log(EPS))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A tiny wote preset with FITTED as its calibration, exported; the uncalibrated torch copy of its weights."""
    torch.manual_seed(3)
    model = PlanS(TINY["wote"]).eval()
    raw = PlanS(TINY["wote"]).eval()
    raw.load_state_dict(model.state_dict())  # the calibration is not in the state dict: raw stays the identity
    set_calibration(model, FITTED)
    out = tmp_path_factory.mktemp("calibrated")
    with quiet():
        export_preset(model, out)
    return out, raw


@pytest.fixture(scope="module")
def app(calibrated, tiny):
    out, _ = calibrated
    with TestClient(create_app(make_settings(tiny, model_dir=out, models=["wote"], warmup=False))) as client:
        yield client


def predict(app: TestClient, inputs: dict[str, np.ndarray], parameters: dict) -> dict[str, np.ndarray]:
    return read_response(app.post("/v1/models/wote/predict", content=msgpack_body(inputs, parameters), headers=MSG))


@pytest.mark.parametrize("source", COST_SOURCES)
def test_a_request_without_lambda_is_fused_at_its_sources_default_lambda(app, source):
    inputs = make_inputs(TINY["wote"], batch=3, seed=40)
    params = {"cost_source": source, "outputs": ["anchor_cost", "fused_scores", "best_anchor"]}
    got = predict(app, inputs, params)
    want = fused_reference(inputs["scores"], got["anchor_cost"], FITTED[source].default_lambda)
    np.testing.assert_allclose(got["fused_scores"], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got["best_anchor"], np.argmax(got["fused_scores"], axis=1))
    at_one = fused_reference(inputs["scores"], got["anchor_cost"], 1.0)  # the default this replaces
    assert np.abs(at_one - want).max() > 1e-2  # the test tells the two defaults apart
    named = predict(app, inputs, dict(params, **{"lambda": 1.0}))  # a lambda the request names still wins
    np.testing.assert_allclose(named["fused_scores"], at_one, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("source", COST_SOURCES)
def test_served_anchor_cost_is_scale_times_the_raw_cost_plus_offset(app, calibrated, source):
    _, raw = calibrated
    inputs = make_inputs(TINY["wote"], batch=2, seed=41)
    got = predict(app, inputs, {"cost_source": source, "outputs": ["anchor_cost"]})
    feeds = dict(inputs, lam=np.ones(2, np.float32))
    c_raw = torch_reference(raw, source, feeds)["anchor_cost"].astype(np.float64)  # the uncalibrated graph's c
    cal = FITTED[source]
    np.testing.assert_allclose(got["anchor_cost"], cal.scale * c_raw + cal.offset, rtol=1e-4, atol=1e-4)
    assert np.abs(c_raw - got["anchor_cost"]).max() > 1e-2  # the calibration is applied, not skipped


def test_model_metadata_publishes_the_graphs_cost_calibration(app, calibrated):
    out, _ = calibrated
    for source in COST_SOURCES:
        sess = ort.InferenceSession(str(out / "wote" / f"{source}.onnx"), providers=["CPUExecutionProvider"])
        recorded = json.loads(sess.get_modelmeta().custom_metadata_map[META_CALIBRATION])
        v2 = app.get("/v2/models/wote").json()["parameters"]["cost_calibration"]
        v1 = app.get("/v1/models").json()["models"]["wote"]["cost_calibration"]
        assert v2[source] == v1[source] == recorded[source]
        fitted = FITTED[source]
        assert v2[source] == {"scale": fitted.scale, "offset": fitted.offset, "default_lambda": fitted.default_lambda}


def test_resworld_fuses_no_rewards_and_publishes_no_calibration(client):
    assert "cost_calibration" not in client.get("/v2/models/resworld").json()["parameters"]
    assert "cost_calibration" not in client.get("/v1/models").json()["models"]["resworld"]


def test_a_graph_without_calibration_metadata_serves_lambda_one_and_the_identity(tiny, tmp_path):
    shutil.copytree(tiny.model_dir / "wote", tmp_path / "wote")
    for path in (tmp_path / "wote").glob("*.onnx"):
        proto = onnx.load(str(path))
        kept = [p for p in proto.metadata_props if p.key != META_CALIBRATION]
        del proto.metadata_props[:]
        proto.metadata_props.extend(kept)
        onnx.save(proto, str(path))
    api = serving_api("wote", make_settings(tiny, model_dir=tmp_path, models=["wote"], warmup=False))
    api.setup()
    assert all(META_CALIBRATION not in e.metadata for e in api.engines.values())  # stripped indeed
    for source in COST_SOURCES:
        assert api.parse_parameters({"cost_source": source}).lam == 1.0
        assert api.calibration[source] == {"scale": 1.0, "offset": 0.0, "default_lambda": 1.0}


def test_a_request_files_lambda_reaches_the_server_through_both_clients(server, tiny, tmp_path):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=42)
    path = tmp_path / "req.msgpack"
    path.write_bytes(msgpack_body(inputs, {"cost_source": "rule", "lambda": 0.5}))
    arrays, parameters = load_request(path)
    assert parameters == {"cost_source": "rule", "lambda": 0.5}  # the wire name, as tritonclient must send it
    with Client(server) as client:
        ours = client.predict("wote", **arrays, **parameters)
    theirs = []
    for name, array in arrays.items():
        theirs.append(triton.InferInput(name, list(array.shape), np_to_triton_dtype(array.dtype)))
        theirs[-1].set_data_from_numpy(array, binary_data=True)
    result = triton.InferenceServerClient(server.removeprefix("http://")).infer("wote", theirs, parameters=parameters)
    want = torch_reference(tiny.models["wote"], "rule", dict(inputs, lam=np.full(1, 0.5, np.float32)))["fused_scores"]
    np.testing.assert_allclose(ours["fused_scores"], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(result.as_numpy("fused_scores"), want, rtol=1e-5, atol=1e-5)


def test_the_client_refuses_lam_and_lambda_together_before_sending(tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=43)
    with pytest.raises(TypeError, match="both lam and lambda"):
        Client("http://127.0.0.1:9").predict("wote", **inputs, lam=0.5, **{"lambda": 2.0})
