"""Hypothesis on the gRPC decoder: the raw-tensor split, the request decoding down to a run, the hand-framed reply.

References: protobuf's own parser (tritonclient's copy of Triton's proto) for what a message holds, and the
same ok-or-4xx property as the HTTP decoders. Fast runs go in `make test`; `pytest -m slow` runs the full counts.
"""

from __future__ import annotations

import numpy as np
import pytest
import tritonclient.grpc.service_pb2 as triton_pb2
from hypothesis import given
from hypothesis import strategies as st

from service.dtypes import NUMPY_TO_V2
from service.errors import ApiError
from service.grpc import wire
from service.protocol.grpc import from_grpc
from service.serving import ServingAPI
from service.shm import Lease
from tests.helpers.fuzz import FAST, FULL, fuzz
from tests.helpers.tiny import TINY, make_inputs

LIMIT = 1 << 20
PARAMETER_VALUES = {  # InferParameter's choices and what each may hold
    "double_param": st.floats(),
    "int64_param": st.integers(-(2**63), 2**63 - 1),
    "bool_param": st.booleans(),
    "string_param": st.sampled_from(["learned", "rule", "float16", "cost_map,fused_scores", "", "x"]),
}
OTHER_TYPES = st.sampled_from(["FP16", "INT64", "FP64", "BYTES", ""])
PARAMETER_NAMES = st.sampled_from(["lambda", "cost_source", "outputs", "output_dtype", "x", "triton_y"])
OUTPUT_NAMES = st.sampled_from(["cost_map", "fused_scores", "prior_queries", "x"])
SIZES = [pytest.param(FAST, id="fast"), pytest.param(FULL, id="full", marks=pytest.mark.slow)]


def protobuf_parse(message: bytes):
    """protobuf's reading of the bytes, or None where it refuses them."""
    try:
        return triton_pb2.ModelInferRequest.FromString(message)
    except Exception:  # DecodeError
        return None


def split_or_none(message: bytes):
    try:
        return wire.split_request(message)
    except ApiError as exc:
        assert exc.status in (400, 413) and exc.message.startswith(("body", "inputs")), exc.message  # wire.py's bounds
        return None


def same_as_protobuf(message: bytes) -> bool:
    """Where the split accepts, it holds what protobuf reads: the metadata and each raw tensor, byte for byte."""
    ours, theirs = split_or_none(message), protobuf_parse(message)
    if ours is None:
        return True  # the split may refuse more (group wire types), never accept what protobuf refuses
    assert theirs is not None
    request, raws = ours
    assert [bytes(r) for r in raws] == list(theirs.raw_input_contents)
    del theirs.raw_input_contents[:]
    assert triton_pb2.ModelInferRequest.FromString(request.SerializeToString()) == theirs
    return True


@st.composite
def requests(draw, model: str) -> bytes:
    """A good request of `model` (raw or typed contents), with inputs dropped, cut, renamed, or of other types."""
    clean = draw(st.integers(0, 3)) == 0  # a quarter of the cases: the good request as it is

    def fault(one_in: int) -> bool:
        return not clean and draw(st.integers(0, one_in - 1)) == 0

    message = triton_pb2.ModelInferRequest(model_name=model, id=draw(st.text(max_size=4)))
    typed = draw(st.integers(0, 4)) == 0
    for name, arr in make_inputs(TINY[model], batch=draw(st.integers(1, 2))).items():
        if fault(10):
            continue
        datatype = draw(OTHER_TYPES) if fault(10) else NUMPY_TO_V2[arr.dtype.name]
        shape = draw(st.lists(st.integers(-2, 40), max_size=5)) if fault(10) else list(arr.shape)
        tensor = message.inputs.add(name="ego" if fault(20) else name, datatype=datatype, shape=shape)
        if typed:
            contents = tensor.contents.uint_contents if arr.dtype == np.uint8 else tensor.contents.fp32_contents
            contents.extend(arr.reshape(-1).tolist())
        else:
            data = arr.tobytes()
            message.raw_input_contents.append(data[: draw(st.integers(0, len(data)))] if fault(10) else data)
    if fault(2):
        message.raw_input_contents.append(draw(st.binary(max_size=64)))
    for key in [] if clean else draw(st.lists(PARAMETER_NAMES, max_size=3)):
        kind = draw(st.sampled_from(list(PARAMETER_VALUES)))
        setattr(message.parameters[key], kind, draw(PARAMETER_VALUES[kind]))
    for name in [] if clean else draw(st.lists(OUTPUT_NAMES, max_size=2)):
        message.outputs.add(name=name)
    return message.SerializeToString()


def run(api: ServingAPI, message: bytes) -> str:
    """The ModelInfer path's decoding, then the engine; 'ok' or the ApiError's 4xx status."""
    try:
        request, raws = wire.split_request(message)
        decoded = from_grpc(request, raws, api, LIMIT, Lease(None))
        api.run([api.decode(decoded)])
    except ApiError as exc:
        assert 400 <= exc.status < 500, f"{exc.status}: {exc.message}"
        return str(exc.status)
    return "ok"


@pytest.mark.parametrize("n", SIZES)
def test_random_bytes_split_as_protobuf_reads_them_or_get_a_400(n):
    @fuzz(n)
    @given(st.binary(max_size=256) | st.just(b"\xff" * 11) | st.just(b":\x85\x80\x80\x80\x10"))
    def check(message):
        assert same_as_protobuf(message)

    check()


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("model", ["wote", "resworld"])
def test_mutated_requests_split_without_copies_and_run_or_get_a_4xx(apis, model, n):
    seen = set()

    @fuzz(n)
    @given(requests(model), st.integers(0, 9))
    def check(message, cut):
        if cut == 0:
            message = message[: len(message) // 2]  # truncated mid-field
        assert same_as_protobuf(message)
        split = split_or_none(message)
        if split is not None:
            assert all(raw.obj is message for raw in split[1])  # views into the received bytes, not copies
        seen.add(run(apis[model], message))

    check()
    assert "ok" in seen and len(seen) > 1, seen


@pytest.mark.parametrize("n", SIZES)
def test_accepted_raw_inputs_are_the_bytes_sent(apis, n):
    @fuzz(n)
    @given(st.integers(0, 2**32 - 1))
    def check(seed):
        arrays = make_inputs(TINY["wote"], batch=1, seed=seed)
        message = triton_pb2.ModelInferRequest(model_name="wote")
        for name, arr in arrays.items():
            message.inputs.add(name=name, datatype=NUMPY_TO_V2[arr.dtype.name], shape=list(arr.shape))
            message.raw_input_contents.append(arr.tobytes())
        request, raws = wire.split_request(message.SerializeToString())
        parsed = from_grpc(request, raws, apis["wote"], LIMIT, Lease(None))
        for name, arr in arrays.items():
            np.testing.assert_array_equal(parsed.arrays[name], arr)

    check()


@pytest.mark.parametrize("n", SIZES)
def test_the_framed_reply_is_what_protobuf_would_serialize(n):
    @fuzz(n)
    @given(
        st.lists(st.binary(max_size=300), max_size=4), st.text(max_size=8), st.lists(st.text(max_size=4), max_size=3)
    )
    def check(raws, model, names):
        head = triton_pb2.ModelInferResponse(model_name=model, outputs=[{"name": n} for n in names])
        framed = wire.join_response(head.SerializeToString(), [memoryview(r) for r in raws])
        got = triton_pb2.ModelInferResponse.FromString(framed)
        head.raw_output_contents.extend(raws)
        assert got == head

    check()
