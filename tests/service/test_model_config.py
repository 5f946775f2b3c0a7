"""Triton's model configuration over HTTP and gRPC, checked against Triton's own messages (tritonclient's
model_config.proto) and against what the server really accepts."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
import tritonclient.grpc.model_config_pb2 as triton_config
import tritonclient.http as th
from google.protobuf import descriptor_pb2, json_format

from service.grpc import descriptor
from tests.helpers.grpc_pair import grpc_failure, http_failure, serve_both, tensors
from tests.helpers.tiny import make_inputs

TOKEN = "config-token-for-the-tests"
SETTINGS = {  # every figure the configuration reports, set away from its default
    "max_batch_size": 8,
    "max_queue_delay_ms": 2.5,
    "priority_levels": 3,
    "default_priority": 2,
    "queue_limit": 17,
    "request_timeout_s": 4.0,
}
CONFIG_TYPE = {"FP32": "TYPE_FP32", "FP16": "TYPE_FP16", "UINT8": "TYPE_UINT8", "INT64": "TYPE_INT64"}  # by hand


@pytest.fixture(scope="module")
def pair(tiny):
    with serve_both(tiny, api_token=TOKEN, **SETTINGS) as pair:
        yield pair


def headers() -> dict[str, str]:
    return {"authorization": f"Bearer {TOKEN}"}


def http_config(http: str, model: str) -> dict:
    answer = httpx.get(f"http://{http}/v2/models/{model}/config", headers=headers())
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_enums_number_as_tritons_model_config_proto():
    """Field numbers are checked by test_grpc.py; the enum values (data types, instance kinds, timeout actions)
    here, against tritonclient's copy of model_config.proto."""
    ours, theirs = descriptor_pb2.FileDescriptorProto(), descriptor_pb2.FileDescriptorProto()
    ours.ParseFromString(descriptor.SERIALIZED)
    triton_config.DESCRIPTOR.CopyToProto(theirs)

    def enums(file: descriptor_pb2.FileDescriptorProto) -> dict[str, dict[str, int]]:
        nested = [(f"{m.name}.{e.name}", e) for m in file.message_type for e in m.enum_type]
        return {name: {v.name: v.number for v in e.value} for name, e in [(e.name, e) for e in file.enum_type] + nested}

    mine, reference = enums(ours), enums(theirs)
    assert {"DataType", "ModelInstanceGroup.Kind", "ModelQueuePolicy.TimeoutAction"} <= mine.keys()
    for name, values in mine.items():
        assert values == reference[name], name


@pytest.mark.parametrize("model", ["wote", "resworld"])
def test_grpc_config_is_the_http_config_in_tritons_own_message(pair, model):
    """tritonclient.grpc parses the ModelConfig RPC into Triton's ModelConfig class; the HTTP JSON parsed strictly
    into the same class (no field Triton does not have) must equal it."""
    http, addr = pair
    got = tg.InferenceServerClient(addr).get_model_config(model, headers=headers()).config
    want = json_format.ParseDict(http_config(http, model), triton_config.ModelConfig())
    assert got == want
    assert got.name == model and got.platform == "onnxruntime_onnx"


@pytest.mark.parametrize("model", ["wote", "resworld"])
def test_config_tensors_are_the_metadata_tensors_without_the_batch_axis(pair, model):
    http, _ = pair
    config = http_config(http, model)
    meta = httpx.get(f"http://{http}/v2/models/{model}", headers=headers()).json()
    for key, meta_key in (("input", "inputs"), ("output", "outputs")):
        tensors_ = {t["name"]: t for t in config[key]}
        assert list(tensors_) == [t["name"] for t in meta[meta_key]]
        for t in meta[meta_key]:
            entry = tensors_[t["name"]]
            assert entry["data_type"] == CONFIG_TYPE[t["datatype"]]
            shape = t["shape"][1:]
            assert entry["dims"] == (shape or [1]) and ("reshape" in entry) == (not shape), t["name"]


@pytest.mark.parametrize("model", ["wote", "resworld"])
def test_optional_inputs_are_exactly_those_a_request_may_leave_out(pair, tiny, model):
    """The server is the reference: leaving out an input marked optional is answered (style's place taken by
    history), leaving out any other one is a 400 naming it."""
    http, _ = pair
    client = th.InferenceServerClient(http)
    arrays = make_inputs(tiny.configs[model], batch=1, seed=2)
    history = make_inputs(tiny.configs[model], batch=1, seed=2, history=True)["history"]
    inputs = http_config(http, model)["input"]
    assert {i["name"] for i in inputs if i["optional"]} >= {"style", "history"}
    for entry in inputs:
        name = entry["name"]
        sent = {n: a for n, a in arrays.items() if n != name} | ({"history": history} if name == "style" else {})
        call = lambda sent=sent: client.infer(model, tensors(th, sent), headers=headers())  # noqa: E731
        if entry["optional"]:
            assert call().as_numpy("cost_map") is not None, name
        else:
            status, message = http_failure(call)
            assert status == "400" and f"inputs.{name}" in message, (name, message)


def test_batching_priority_and_instances_are_the_settings(pair):
    http, _ = pair
    config = http_config(http, "wote")
    batching = config["dynamic_batching"]
    assert config["max_batch_size"] == SETTINGS["max_batch_size"]
    assert batching["max_queue_delay_microseconds"] == 2500
    assert batching["preferred_batch_size"] == [SETTINGS["max_batch_size"]]
    assert (batching["priority_levels"], batching["default_priority_level"]) == (3, 2)
    policy = batching["default_queue_policy"]
    assert (policy["max_queue_size"], policy["default_timeout_microseconds"]) == (17, 4_000_000)
    assert [(g["kind"], g["count"]) for g in config["instance_group"]] == [("KIND_CPU", 1)]


def test_parameters_carry_the_cost_sources_and_the_metadata_calibration(pair):
    http, _ = pair
    meta = httpx.get(f"http://{http}/v2/models/wote", headers=headers()).json()["parameters"]
    params = {k: v["string_value"] for k, v in http_config(http, "wote")["parameters"].items()}
    assert params["cost_source"].split(",") == meta["cost_source"]
    assert json.loads(params["cost_calibration"]) == meta["cost_calibration"]
    resworld = {k: v["string_value"] for k, v in http_config(http, "resworld")["parameters"].items()}
    assert "cost_calibration" not in resworld  # no reward fusion: nothing calibrated


def test_an_unknown_model_or_version_or_no_token_is_refused_naming_it(pair):
    http, addr = pair
    grpc_client = tg.InferenceServerClient(addr)
    code, message = grpc_failure(lambda: grpc_client.get_model_config("nope", headers=headers()))
    assert code == "NOT_FOUND" and "nope" in message
    code, message = grpc_failure(lambda: grpc_client.get_model_config("wote", "7", headers=headers()))
    assert code == "NOT_FOUND" and message.startswith("version:")
    code, _ = grpc_failure(lambda: grpc_client.get_model_config("wote"))
    assert code == "UNAUTHENTICATED"
    assert httpx.get(f"http://{http}/v2/models/nope/config", headers=headers()).status_code == 404
    assert httpx.get(f"http://{http}/v2/models/wote/config").status_code == 401
    assert grpc_client.get_model_config("wote", "1", headers=headers()).config.name == "wote"  # the served one


def test_tritonclient_http_at_the_served_version_gets_what_the_unversioned_routes_give(pair, tiny):
    """Triton's optional `/versions/{v}` segment (what tritonclient and perf_analyzer send when a version is named):
    version "1" answers as the unversioned route, any other version is a 404 naming it, an unknown model first."""
    http, _ = pair
    client = th.InferenceServerClient(http)
    arrays = make_inputs(tiny.configs["wote"], batch=1, seed=3)
    assert client.get_model_config("wote", "1", headers=headers()) == http_config(http, "wote")
    meta = httpx.get(f"http://{http}/v2/models/wote", headers=headers()).json()
    assert client.get_model_metadata("wote", "1", headers=headers()) == meta
    assert client.is_model_ready("wote", "1", headers=headers())
    before = client.get_inference_statistics("wote", "1", headers=headers())["model_stats"][0]
    plain = client.infer("wote", tensors(th, arrays), headers=headers()).as_numpy("fused_scores")
    versioned = client.infer("wote", tensors(th, arrays), "1", headers=headers()).as_numpy("fused_scores")
    np.testing.assert_array_equal(versioned, plain)
    after = client.get_inference_statistics("wote", "1", headers=headers())["model_stats"][0]
    assert after["inference_stats"]["success"]["count"] == before["inference_stats"]["success"]["count"] + 2
    for call in (
        lambda: client.get_model_config("wote", "7", headers=headers()),
        lambda: client.get_inference_statistics("wote", "7", headers=headers()),
        lambda: client.infer("wote", tensors(th, arrays), "7", headers=headers()),
    ):
        status, message = http_failure(call)
        assert status == "404" and message.startswith("version:") and "'7'" in message, message
    status, message = http_failure(lambda: client.infer("nope", tensors(th, arrays), "1", headers=headers()))
    assert status == "404" and "nope" in message
    assert not client.is_model_ready("wote", "7", headers=headers())
    unauthorized = httpx.post(f"http://{http}/v2/models/wote/versions/1/infer", content=b"{}")
    assert unauthorized.status_code == 401
