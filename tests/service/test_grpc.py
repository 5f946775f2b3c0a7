"""The Open Inference Protocol over gRPC: tritonclient.grpc against a real server, checked against the HTTP V2 route.

The HTTP route (itself checked against torch in test_e2e) is the reference: over gRPC the same call must give the
same arrays, the same error message under the matching code, and the same shared-memory registry.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
import tritonclient.grpc.service_pb2 as triton_pb2
import tritonclient.grpc.service_pb2_grpc as triton_grpc
import tritonclient.http as th
import tritonclient.utils.shared_memory as triton_shm
from fastapi.testclient import TestClient
from google.protobuf import descriptor_pb2
from tritonclient.utils import InferenceServerException

from bench import grpc_load
from service.app import create_app
from service.grpc import descriptor, regenerate
from service.grpc.messages import POOL
from tests.helpers.net import free_port, serve
from tests.helpers.tiny import make_inputs, make_settings

TOKEN = "grpc-token-for-the-tests"
AUTH = {"authorization": f"Bearer {TOKEN}"}
V2 = {"float32": "FP32", "float16": "FP16", "uint8": "UINT8", "int64": "INT64"}
SOURCES = [("wote", "learned"), ("wote", "rule"), ("wote", "residual"), ("resworld", "learned")]
# what each HTTP status must be over gRPC: written out here, not read from service.grpc.status
CODE_OF_HTTP = {
    "400": "INVALID_ARGUMENT",
    "401": "UNAUTHENTICATED",
    "404": "NOT_FOUND",
    "413": "RESOURCE_EXHAUSTED",
    "422": "INVALID_ARGUMENT",
    "503": "UNAVAILABLE",
    "504": "DEADLINE_EXCEEDED",
}


def auth() -> dict[str, str]:
    """The token's header, fresh each call: tritonclient.http adds its own headers to the dict it is given."""
    return dict(AUTH)


@contextmanager
def serve_both(tiny, **overrides: object) -> Iterator[tuple[str, str]]:
    """A real server with gRPC on a free loopback port: (HTTP host:port, gRPC host:port)."""
    port = free_port()
    with serve(make_settings(tiny, grpc_port=port, grpc_host="127.0.0.1", **overrides)) as url:
        yield url.removeprefix("http://"), f"127.0.0.1:{port}"


@pytest.fixture(scope="module")
def both(tiny):
    """Token and shared memory on, default batching."""
    with serve_both(tiny, api_token=TOKEN, shared_memory=True) as pair:
        yield pair


@pytest.fixture(scope="module")
def slow(tiny):
    """One request queued at most, each waiting up to 1 s for a batch of 32: the queue is easy to watch."""
    with serve_both(tiny, max_queue_delay_ms=1000.0, max_batch_size=32, queue_limit=1) as pair:
        yield pair


def tensors(module, arrays: dict[str, np.ndarray]) -> list:
    """tritonclient inputs (http or grpc) carrying `arrays` as raw/binary data."""
    out = []
    for name, arr in arrays.items():
        tensor = module.InferInput(name, list(arr.shape), V2[arr.dtype.name])
        tensor.set_data_from_numpy(arr)
        out.append(tensor)
    return out


def both_answers(pair, model: str, arrays: dict, parameters: dict, outputs: list[str]) -> tuple[dict, dict]:
    """The same call over HTTP (binary) and gRPC: {output: array} from each."""
    http, grpc_addr = pair
    h = th.InferenceServerClient(http).infer(
        model,
        tensors(th, arrays),
        parameters=parameters,
        headers=auth(),
        outputs=[th.InferRequestedOutput(n) for n in outputs],
    )
    g = tg.InferenceServerClient(grpc_addr).infer(
        model,
        tensors(tg, arrays),
        parameters=parameters,
        headers=auth(),
        outputs=[tg.InferRequestedOutput(n) for n in outputs],
    )
    return {n: h.as_numpy(n) for n in outputs}, {n: g.as_numpy(n) for n in outputs}


def grpc_failure(call) -> tuple[str, str]:
    """(gRPC code name, message) of a tritonclient.grpc call that must fail."""
    with pytest.raises(InferenceServerException) as info:
        call()
    return info.value.status().removeprefix("StatusCode."), info.value.message()


def http_failure(call) -> tuple[str, str]:
    with pytest.raises(InferenceServerException) as info:
        call()
    return info.value.status(), info.value.message()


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
    """Triton's grpc_service.proto (tritonclient's copy) is the reference for every message and RPC we define."""
    ours, theirs = descriptor_pb2.FileDescriptorProto(), descriptor_pb2.FileDescriptorProto()
    ours.ParseFromString(descriptor.SERIALIZED)
    triton_pb2.DESCRIPTOR.CopyToProto(theirs)
    reference = {m.name: _fields(m) for m in theirs.message_type}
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


# -- errors ------------------------------------------------------------------------------------------------
BAD = (
    "wrong shape",
    "wrong dtype",
    "non-finite",
    "unknown input",
    "missing input",
    "unknown parameter",
    "unknown cost source",
    "unknown output",
)


def _bad_case(cfg, case: str) -> tuple[dict, dict]:
    """(inputs, parameters) of one bad call; `outputs` is a comma-separated string as over gRPC."""
    good = make_inputs(cfg, batch=1, seed=1)
    return {
        "wrong shape": (dict(good, bev=good["bev"][:, :, :4]), {}),
        "wrong dtype": (dict(good, ego=good["ego"].astype(np.float16)), {}),
        "non-finite": (dict(good, bev=np.full_like(good["bev"], np.nan)), {}),
        "unknown input": (dict(good, extra=good["ego"]), {}),
        "missing input": ({k: v for k, v in good.items() if k != "anchors"}, {}),
        "unknown parameter": (good, {"temperature": 2.0}),
        "unknown cost source": (good, {"cost_source": "oracle"}),
        "unknown output": (good, {"outputs": "cost_map,nope"}),
    }[case]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_gets_the_http_message_under_the_matching_code(both, tiny, case):
    arrays, parameters = _bad_case(tiny.configs["wote"], case)
    http, addr = both
    h_parameters = dict(parameters)
    if "outputs" in h_parameters:  # a list over HTTP
        h_parameters["outputs"] = h_parameters["outputs"].split(",")
    status, h_message = http_failure(
        lambda: th.InferenceServerClient(http).infer(
            "wote", tensors(th, arrays), parameters=h_parameters, headers=auth()
        )
    )
    code, g_message = grpc_failure(
        lambda: tg.InferenceServerClient(addr).infer("wote", tensors(tg, arrays), parameters=parameters, headers=auth())
    )
    assert code == CODE_OF_HTTP[status] and g_message == h_message


def test_unknown_model_and_the_token(both, tiny):
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    client = tg.InferenceServerClient(both[1])
    code, message = grpc_failure(lambda: client.infer("nope", tensors(tg, arrays), headers=auth()))
    assert code == "NOT_FOUND" and "nope" in message
    for headers in ({}, {"authorization": "Bearer not-the-token-at-all"}, {"authorization": TOKEN}):
        code, message = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays), headers=headers))
        assert code == "UNAUTHENTICATED" and "authorization" in message
    code, _ = grpc_failure(lambda: client.get_model_metadata("wote"))
    assert code == "UNAUTHENTICATED"
    assert client.is_server_live()  # health stays open, as over HTTP


def test_raw_contents_that_do_not_fit_are_invalid_argument(both, tiny):
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    request = triton_pb2.ModelInferRequest(model_name="wote")
    for name, arr in arrays.items():
        request.inputs.add(name=name, datatype=V2[arr.dtype.name], shape=list(arr.shape))
        request.raw_input_contents.append(arr.tobytes()[:-1] if name == "ego" else arr.tobytes())
    with grpc.insecure_channel(both[1]) as channel, pytest.raises(grpc.RpcError) as info:
        triton_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, metadata=tuple(AUTH.items()))
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "inputs.ego" in info.value.details()
    request.raw_input_contents[list(arrays).index("ego")] = arrays["ego"].tobytes()
    request.raw_input_contents.pop()  # one input short of raw contents
    with grpc.insecure_channel(both[1]) as channel, pytest.raises(grpc.RpcError) as info:
        triton_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, metadata=tuple(AUTH.items()))
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "raw_input_contents" in info.value.details()


def test_a_message_over_max_body_bytes_is_resource_exhausted(tiny):
    arrays = make_inputs(tiny.configs["wote"], batch=4)  # bev alone is 32 KiB
    with serve_both(tiny, max_body_bytes=8192) as (http, addr):
        status, _ = http_failure(lambda: th.InferenceServerClient(http).infer("wote", tensors(th, arrays)))
        code, _ = grpc_failure(lambda: tg.InferenceServerClient(addr).infer("wote", tensors(tg, arrays)))
        assert status == "413" and code == CODE_OF_HTTP[status]
        small = make_inputs(tiny.configs["wote"], batch=1, anchors=2)
        small["bev"] = small["bev"][:, :, :4, :4]  # under the limit, but the wrong grid
        code, message = grpc_failure(lambda: tg.InferenceServerClient(addr).infer("wote", tensors(tg, small)))
        assert code == "INVALID_ARGUMENT" and "inputs.bev" in message  # under the limit it is read and checked


# -- deadlines, cancellation, a full queue -----------------------------------------------------------------
def test_a_call_past_its_deadline_leaves_the_queue(slow, tiny):
    """queue_limit=1: the second call is served only if the first, past its deadline, left the queue."""
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    client = tg.InferenceServerClient(slow[1])
    start = time.perf_counter()
    code, _ = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays), client_timeout=0.3))
    assert code == "DEADLINE_EXCEEDED" and time.perf_counter() - start < 0.9  # well before the 1 s batch window
    time.sleep(0.1)
    assert client.infer("wote", tensors(tg, arrays), client_timeout=10).as_numpy("fused_scores").shape == (1, 16)


def test_a_cancelled_call_leaves_the_queue(slow, tiny):
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    client = tg.InferenceServerClient(slow[1])
    done = threading.Event()
    call = client.async_infer("wote", tensors(tg, arrays), callback=lambda result, error: done.set())
    time.sleep(0.2)
    call.cancel()
    assert done.wait(5)
    time.sleep(0.1)
    assert client.infer("wote", tensors(tg, arrays), client_timeout=10).as_numpy("best_anchor").shape == (1,)


def test_a_full_queue_is_unavailable(slow, tiny):
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    client = tg.InferenceServerClient(slow[1])
    results = []
    client.async_infer("wote", tensors(tg, arrays), callback=lambda result, error: results.append((result, error)))
    time.sleep(0.2)
    code, message = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays)))
    assert code == "UNAVAILABLE" and "queue_limit" in message
    deadline = time.monotonic() + 5
    while not results and time.monotonic() < deadline:
        time.sleep(0.05)
    assert results and results[0][1] is None, results


# -- shared memory -----------------------------------------------------------------------------------------
def test_shared_memory_over_grpc_shares_the_http_registry(both, tiny):
    """A region registered over gRPC serves an HTTP status (and the reverse); inputs and outputs placed in
    regions over gRPC give the HTTP answer."""
    http, addr = both
    g, h = tg.InferenceServerClient(addr), th.InferenceServerClient(http)
    arrays = make_inputs(tiny.configs["wote"], batch=2, seed=9)
    want, _ = both_answers(both, "wote", arrays, {"cost_source": "residual"}, ["fused_scores", "cost_map"])
    in_bytes = sum(a.nbytes for a in arrays.values())
    out_bytes = want["fused_scores"].nbytes + want["cost_map"].nbytes
    key = f"/plans_grpc_test_{time.time_ns()}"
    inputs_h = triton_shm.create_shared_memory_region("in", key + "_in", in_bytes)
    outputs_h = triton_shm.create_shared_memory_region("out", key + "_out", out_bytes)
    try:
        triton_shm.set_shared_memory_region(inputs_h, list(arrays.values()))
        g.register_system_shared_memory("in", key + "_in", in_bytes, headers=auth())
        h.register_system_shared_memory("out", key + "_out", out_bytes, headers=auth())
        assert sorted(r["name"] for r in h.get_system_shared_memory_status(headers=auth())) == ["in", "out"]
        assert sorted(g.get_system_shared_memory_status(headers=auth()).regions) == ["in", "out"]
        placed, offset = [], 0
        for name, arr in arrays.items():
            tensor = tg.InferInput(name, list(arr.shape), V2[arr.dtype.name])
            tensor.set_shared_memory("in", arr.nbytes, offset)
            placed.append(tensor)
            offset += arr.nbytes
        requested = [tg.InferRequestedOutput("fused_scores"), tg.InferRequestedOutput("cost_map")]
        requested[1].set_shared_memory("out", want["cost_map"].nbytes)
        requested[0].set_shared_memory("out", want["fused_scores"].nbytes, want["cost_map"].nbytes)
        reply = g.infer("wote", placed, outputs=requested, parameters={"cost_source": "residual"}, headers=auth())
        assert len(reply.get_response().raw_output_contents) == 0
        cost_map = triton_shm.get_contents_as_numpy(outputs_h, np.float32, want["cost_map"].shape)
        fused = triton_shm.get_contents_as_numpy(
            outputs_h, np.float32, want["fused_scores"].shape, want["cost_map"].nbytes
        )
        np.testing.assert_array_equal(cost_map, want["cost_map"])
        np.testing.assert_array_equal(fused, want["fused_scores"])
        g.unregister_system_shared_memory(headers=auth())
        assert h.get_system_shared_memory_status(headers=auth()) == []
    finally:
        triton_shm.destroy_shared_memory_region(inputs_h)
        triton_shm.destroy_shared_memory_region(outputs_h)


def test_shared_memory_misuse_is_invalid_argument_or_not_found(both):
    client = tg.InferenceServerClient(both[1])
    code, message = grpc_failure(
        lambda: client.register_system_shared_memory("x", "/plans_no_such_object", 64, headers=auth())
    )
    assert code == "PERMISSION_DENIED" and "key" in message  # a missing object is refused as a foreign one (403)
    code, message = grpc_failure(lambda: client.get_system_shared_memory_status("never-registered", headers=auth()))
    assert code == "NOT_FOUND" and "never-registered" in message


def test_unserved_rpcs_are_unimplemented(both):
    with grpc.insecure_channel(both[1]) as channel, pytest.raises(grpc.RpcError) as info:
        triton_grpc.GRPCInferenceServiceStub(channel).ModelConfig(triton_pb2.ModelConfigRequest(name="wote"))
    assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED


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
