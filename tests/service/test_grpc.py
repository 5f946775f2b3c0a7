"""The Open Inference Protocol over gRPC: tritonclient.grpc against a real server, checked against the HTTP V2 route.

The HTTP route (itself checked against torch in test_e2e) is the reference: over gRPC the same call must give the
same arrays, the same error message under the matching code, and the same shared-memory registry (the failures
and shared memory: test_grpc_errors.py).
"""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
import tritonclient.grpc.model_config_pb2 as triton_config_pb2
import tritonclient.grpc.service_pb2 as triton_pb2
import tritonclient.grpc.service_pb2_grpc as triton_grpc
from fastapi.testclient import TestClient
from google.protobuf import descriptor_pb2

from bench import grpc_load
from service.app import create_app
from service.grpc import descriptor, regenerate
from service.grpc.messages import POOL
from tests.helpers.grpc_pair import (
    AUTH,
    TOKEN,
    V2,
    auth,
    both_answers,
    grpc_failure,
    serve_both,
    tensors,
)
from tests.helpers.net import free_port
from tests.helpers.tiny import make_inputs, make_settings

SOURCES = [("wote", "learned"), ("wote", "rule"), ("wote", "residual"), ("resworld", "learned")]


@pytest.fixture(scope="module")
def both(tiny):
    """Token and shared memory on, default batching."""
    with serve_both(tiny, api_token=TOKEN, shared_memory=True) as pair:
        yield pair


# -- the interface ---------------------------------------------------------------------------------------
def test_committed_descriptor_is_what_protoc_makes_of_the_proto():
    assert regenerate.render(regenerate.compile_proto()) == regenerate.TARGET.read_text(), (
        "service/grpc/descriptor.py is stale: run python -m service.grpc.regenerate"
    )


def _fields(msg) -> dict:
    """name -> (number, type, label, type name) of a message's fields, nested messages under their names."""
    return {f.name: (f.number, f.type, f.label, f.type_name.split(".")[-1]) for f in msg.field} | {
        n.name: _fields(n) for n in msg.nested_type
    }


def _contained(ours: dict, theirs: dict) -> bool:
    def agrees(key: str, value: object) -> bool:
        return key in theirs and (_contained(value, theirs[key]) if isinstance(value, dict) else value == theirs[key])

    return all(agrees(k, v) for k, v in ours.items())


def test_every_field_has_tritons_name_number_and_type():
    """Triton's grpc_service.proto and model_config.proto (tritonclient's copies) are the reference for every
    message and RPC we define."""
    ours, theirs, config = (descriptor_pb2.FileDescriptorProto() for _ in range(3))
    ours.ParseFromString(descriptor.SERIALIZED)
    triton_pb2.DESCRIPTOR.CopyToProto(theirs)
    triton_config_pb2.DESCRIPTOR.CopyToProto(config)
    reference = {m.name: _fields(m) for m in (*theirs.message_type, *config.message_type)}
    for msg in ours.message_type:
        assert _contained(_fields(msg), reference[msg.name]), msg.name
    rpcs = {m.name: (m.input_type, m.output_type) for m in theirs.service[0].method}
    assert all(rpcs[m.name] == (m.input_type, m.output_type) for m in ours.service[0].method)
    service = POOL.FindServiceByName("inference.GRPCInferenceService")
    assert service.full_name == f"{theirs.package}.{theirs.service[0].name}"


# -- health and metadata -----------------------------------------------------------------------------------
def test_health_answers_as_http_does(both):
    http, addr = both
    client = tg.InferenceServerClient(addr)
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("wote", headers=auth()) and client.is_model_ready("resworld")
    assert httpx.get(f"http://{http}/v2/health/ready").status_code == 200
    code, message = grpc_failure(lambda: client.is_model_ready("nope"))
    assert code == "NOT_FOUND" and "nope" in message
    assert httpx.get(f"http://{http}/v2/models/nope/ready").status_code == 404


def test_metadata_equals_the_http_metadata(both):
    http, addr = both
    client = tg.InferenceServerClient(addr)
    server = client.get_server_metadata(as_json=True)
    want = httpx.get(f"http://{http}/v2").json()
    keys = ("name", "version", "extensions")
    assert [server[k] for k in keys] == [want[k] for k in keys]
    for model in ("wote", "resworld"):
        got = client.get_model_metadata(model, headers=auth())
        want = httpx.get(f"http://{http}/v2/models/{model}", headers=auth()).json()
        for kind in ("inputs", "outputs"):
            tensors_ = [{"name": t.name, "datatype": t.datatype, "shape": list(t.shape)} for t in getattr(got, kind)]
            assert tensors_ == want[kind]
        assert (got.name, list(got.versions), got.platform) == (model, want["versions"], want["platform"])


# -- inference ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("model", "source"), SOURCES)
def test_infer_equals_http_for_every_cost_source(both, tiny, model, source):
    arrays = make_inputs(tiny.configs[model], batch=2, seed=3)
    parameters = {"cost_source": source} | ({"lambda": 0.7} if model == "wote" else {})
    wote_outputs = ["cost_map", "anchor_cost", "fused_scores", "best_anchor"]
    outputs = wote_outputs if model == "wote" else ["cost_map", "prior_queries"]
    want, got = both_answers(both, model, arrays, parameters, outputs)
    for name in outputs:
        assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape, name
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_lambda_zero_leaves_the_native_scores(both, tiny):
    """r_fused = r + 0 * max(-softplus(c), log eps) = r: a hand-computed reference."""
    arrays = make_inputs(tiny.configs["wote"], batch=2, seed=5)
    _, got = both_answers(both, "wote", arrays, {"lambda": 0, "cost_source": "learned"}, ["fused_scores"])
    np.testing.assert_array_equal(got["fused_scores"], arrays["scores"])


def test_outputs_parameter_and_float16_output_dtype(both, tiny):
    """`outputs` as a comma list picks the outputs; float16 outputs are the float32 ones rounded by numpy."""
    arrays = make_inputs(tiny.configs["wote"], batch=1, seed=6)
    client = tg.InferenceServerClient(both[1])
    full = client.infer("wote", tensors(tg, arrays), headers=auth())
    half = client.infer(
        "wote",
        tensors(tg, arrays),
        headers=auth(),
        parameters={"outputs": "anchor_cost,best_anchor", "output_dtype": "float16"},
    )
    assert [o.name for o in half.get_response().outputs] == ["anchor_cost", "best_anchor"]
    assert half.get_output("anchor_cost").datatype == "FP16"
    np.testing.assert_array_equal(half.as_numpy("anchor_cost"), full.as_numpy("anchor_cost").astype(np.float16))
    np.testing.assert_array_equal(half.as_numpy("best_anchor"), full.as_numpy("best_anchor"))


def test_typed_contents_give_the_raw_answer(both, tiny):
    """Inputs as fp32/uint contents (Triton's own stub, not tritonclient's raw path) answer as raw inputs do."""
    arrays = make_inputs(tiny.configs["wote"], batch=2, seed=7)
    request = triton_pb2.ModelInferRequest(model_name="wote", id="typed-1")
    for name, arr in arrays.items():
        tensor = request.inputs.add(name=name, datatype=V2[arr.dtype.name], shape=list(arr.shape))
        typed = tensor.contents.uint_contents if arr.dtype == np.uint8 else tensor.contents.fp32_contents
        typed.extend(arr.reshape(-1).tolist())
    request.outputs.add(name="fused_scores")
    with grpc.insecure_channel(both[1]) as channel:
        reply = triton_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, metadata=tuple(AUTH.items()))
    assert reply.id == "typed-1" and [o.name for o in reply.outputs] == ["fused_scores"]
    got = np.frombuffer(reply.raw_output_contents[0], np.float32).reshape(list(reply.outputs[0].shape))
    raw = tg.InferenceServerClient(both[1]).infer("wote", tensors(tg, arrays), headers=auth())
    np.testing.assert_array_equal(got, raw.as_numpy("fused_scores"))


def test_grpc_calls_count_in_the_shared_metrics(both, tiny):
    """The same counters as HTTP: one gRPC call adds one 200 request for its model."""
    http, addr = both

    def answered() -> float:
        text = httpx.get(f"http://{http}/metrics").text
        series = 'plans_request_total{model="resworld",status="200"}'
        line = next((ln for ln in text.splitlines() if ln.startswith(series)), None)
        return float(line.split()[-1]) if line else 0.0

    before = answered()
    arrays = make_inputs(tiny.configs["resworld"], batch=1)
    tg.InferenceServerClient(addr).infer("resworld", tensors(tg, arrays), headers=auth())
    assert answered() == before + 1


# -- the benchmark's load generator ------------------------------------------------------------------------
def test_the_grpc_load_generator_counts_what_the_server_answered(tiny):
    """Every call it counts as answered is one 200 in the server's own counter; a refused call is an error."""
    with serve_both(tiny) as (http, addr):
        _check_load_generator(http, addr, tiny)


def _check_load_generator(http: str, addr: str, tiny) -> None:
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    outputs = ["fused_scores"]

    def answered() -> float:
        series = 'plans_request_total{model="wote",status="200"}'
        text = httpx.get(f"http://{http}/metrics").text
        return float(next((ln.split()[-1] for ln in text.splitlines() if ln.startswith(series)), 0.0))

    before = answered()
    good = grpc_load.closed_loop(addr, grpc_load.request_message("wote", arrays, outputs), 1, 2, 0.5)
    assert good["errors"] == 0 and good["requests"] > 0 and answered() == before + good["requests"]
    bad = grpc_load.closed_loop(addr, grpc_load.request_message("nope", arrays, outputs), 1, 1, 0.2)
    assert bad["errors"] == bad["requests"] > 0 and bad["rps"] == 0


def test_draining_refuses_new_calls_but_stays_live(tiny):
    """As the HTTP DrainGate: once draining, calls get UNAVAILABLE, except liveness."""
    port = free_port()
    app = create_app(make_settings(tiny, grpc_port=port))
    with TestClient(app):  # runs the lifespan, and the gRPC server on its loop
        client = tg.InferenceServerClient(f"127.0.0.1:{port}")
        arrays = make_inputs(tiny.configs["wote"], batch=1)
        assert client.infer("wote", tensors(tg, arrays)).as_numpy("best_anchor").shape == (1,)
        app.state.drain.draining = True
        code, message = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays)))
        assert code == "UNAVAILABLE" and "draining" in message
        assert client.is_server_live()
        assert app.state.drain.idle
