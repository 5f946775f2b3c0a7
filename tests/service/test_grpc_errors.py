"""The Open Inference Protocol over gRPC, its failures: bad input, the token, limits, deadlines, a full queue,
shared memory and its misuse, each checked against the HTTP V2 route's answer.
"""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
import tritonclient.grpc as tg
import tritonclient.grpc.service_pb2 as triton_pb2
import tritonclient.grpc.service_pb2_grpc as triton_grpc
import tritonclient.http as th
import tritonclient.utils.shared_memory as triton_shm

from tests.helpers.grpc_pair import (
    AUTH,
    CODE_OF_HTTP,
    TOKEN,
    V2,
    auth,
    both_answers,
    grpc_failure,
    http_failure,
    serve_both,
    tensors,
)
from tests.helpers.tiny import make_inputs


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


# -- bad input and the token ------------------------------------------------------------------------------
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
        code, message = grpc_failure(lambda headers=headers: client.infer("wote", tensors(tg, arrays), headers=headers))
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
        assert reply.get_response().raw_output_contents == [b"", b""]  # Triton's empty entries for placed outputs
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
        triton_grpc.GRPCInferenceServiceStub(channel).RepositoryIndex(triton_pb2.RepositoryIndexRequest())
    assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED
