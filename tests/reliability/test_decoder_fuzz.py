"""Hypothesis on the wire decoders (v1 msgpack/JSON, V2 header + binary tail) down to the validated job.

Property: every body either decodes to a job that the engine then runs, or is refused with an ApiError
whose status is a 4xx; nothing else is ever raised, and a declared size never allocates before it is
checked. Fast runs go in `make test`; `pytest -m slow tests/reliability` runs the full counts.
"""

from __future__ import annotations

import base64
import json
import re
import tracemalloc

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from model.contract import PARAMETERS
from service import codec
from service.dtypes import NUMPY_TO_V2, V2_TO_NUMPY
from service.errors import ApiError
from service.protocol.v1 import from_v1
from service.protocol.v2 import from_v2
from service.serving import ServingAPI
from tests.helpers.fuzz import FAST, FULL, fuzz
from tests.helpers.tiny import TINY, make_inputs

LIMIT = 1 << 20  # max_bytes of the decoders here: 1 MiB
U64 = (-(2**63), 2**64 - 1)  # what msgpack can carry
FIELD = re.compile(r"^(body|inputs|parameters|outputs|Inference-Header-Content-Length)\b")
SIZES = [pytest.param(FAST, id="fast"), pytest.param(FULL, id="full", marks=pytest.mark.slow)]


def outcome(call) -> str:
    """'ok', or the 4xx status of the ApiError it raised; any other exception propagates (a bug)."""
    try:
        call()
    except ApiError as exc:
        assert 400 <= exc.status < 500, f"{exc.status}: {exc.message}"
        assert FIELD.match(exc.message), exc.message  # the message starts with the field at fault
        return str(exc.status)
    return "ok"


def run_v1(api: ServingAPI, body: bytes, fmt: str) -> None:
    """The v1 route's decoding, then the engine on whatever was accepted."""
    request = from_v1(body, fmt, None, api, LIMIT)
    api.run([api.decode(request)])


def run_v2(api: ServingAPI, body: bytes, header_length: str | None) -> None:
    """The V2 route's decoding, then the engine on whatever was accepted."""
    request = from_v2(body, header_length, api, LIMIT)
    api.run([api.decode(request)])


# -- strategies -------------------------------------------------------------------------------------
def values(ints: st.SearchStrategy[int]) -> st.SearchStrategy:
    """Any msgpack/JSON value, small."""
    leaf = st.none() | st.booleans() | ints | st.floats() | st.text(max_size=8)
    return st.recursive(
        leaf, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3), max_leaves=8
    )


def dims(ints: st.SearchStrategy[int]) -> st.SearchStrategy:
    return (
        st.integers(-3, 40)
        | st.sampled_from([0, 1, 2**31, 2**32 + 1, 2**62])
        | ints
        | st.booleans()
        | st.floats()
        | st.text(max_size=2)
    )


def tensors(ints: st.SearchStrategy[int], binary: bool) -> st.SearchStrategy:
    """A wire tensor, well-formed or not: typed map with any dtype/shape/data, nested list, or junk."""
    dtype = st.sampled_from([*codec.WIRE_DTYPES, "float64", "complex64", "bool", "", "FP32"]) | values(ints)
    shape = st.lists(dims(ints), max_size=10) | values(ints)
    raw = st.binary(max_size=4096)
    data = (raw if binary else raw.map(lambda b: base64.b64encode(b).decode())) | st.text(max_size=16) | values(ints)
    typed = st.fixed_dictionaries({"dtype": dtype, "shape": shape, "data": data}) | st.dictionaries(
        st.sampled_from(["dtype", "shape", "data", "x"]), values(ints), max_size=4
    )
    nested = st.recursive(
        st.floats(width=32) | st.integers(-300, 300), lambda c: st.lists(c, max_size=4), max_leaves=40
    )
    return typed | nested | values(ints)


def mutated_v1(model: str, fmt: str) -> st.SearchStrategy[bytes]:
    """A good request of `model` with inputs dropped, replaced or added, and fuzzed parameters and keys."""
    ints = st.integers(*U64) if fmt == codec.MSGPACK else st.integers()
    good = {n: codec.encode_tensor(a, fmt) for n, a in make_inputs(TINY[model], batch=2).items()}
    for t in good.values():
        if fmt == codec.MSGPACK:
            t["data"] = bytes(t["data"])
    names = st.sampled_from([*good, "history", "semantic", "lam", "x"])

    @st.composite
    def body(draw) -> bytes:
        inputs = {n: t for n, t in good.items() if not draw(st.booleans()) or draw(st.integers(0, 9)) > 0}
        for name in draw(st.lists(names, max_size=3)):
            inputs[name] = draw(tensors(ints, fmt == codec.MSGPACK))
        obj: object = {"inputs": inputs}
        if draw(st.booleans()):
            obj["parameters"] = draw(
                st.dictionaries(st.sampled_from([*PARAMETERS, "x"]), values(ints), max_size=3) | values(ints)
            )
        if draw(st.integers(0, 9)) == 0:
            obj = draw(st.dictionaries(st.text(max_size=8), values(ints), max_size=3)) | draw(
                st.sampled_from([{}, obj])
            )
        if draw(st.integers(0, 19)) == 0:
            obj = draw(values(ints))  # not a map at all
        raw = msgpack.packb(obj, use_bin_type=True) if fmt == codec.MSGPACK else json.dumps(obj).encode()
        cut = draw(st.integers(0, 9))
        return raw[: draw(st.integers(0, len(raw)))] if cut == 0 else raw  # sometimes truncated

    return body()


@st.composite
def v2_bodies(draw, model: str) -> tuple[bytes, str | None]:
    """A V2 body: good inputs (binary or JSON) mixed with fuzzed specs, sizes that may disagree, any header length."""
    specs, tails = [], []
    clean = draw(st.integers(0, 3)) == 0  # a quarter of the cases: the good request as it is
    for name, arr in make_inputs(TINY[model], batch=2).items():
        if not clean and draw(st.integers(0, 9)) == 0:
            continue
        spec = {"name": name, "shape": list(arr.shape), "datatype": NUMPY_TO_V2[arr.dtype.name]}
        if draw(st.booleans()):
            data = arr.tobytes()
            spec["parameters"] = {
                "binary_data_size": len(data) + (0 if clean else draw(st.sampled_from([0, 0, 0, -4, 4, 1])))
            }
            tails.append(data)
        else:
            spec["data"] = arr.reshape(-1).tolist()
        specs.append(spec)
    for _ in range(0 if clean else draw(st.integers(0, 2))):
        specs.insert(
            draw(st.integers(0, len(specs))),
            draw(
                st.dictionaries(
                    st.sampled_from(["name", "shape", "datatype", "data", "parameters"]),
                    values(st.integers()),
                    max_size=5,
                )
                | st.fixed_dictionaries(
                    {
                        "name": st.sampled_from(["ego", "bev", "x"]),
                        "shape": st.lists(dims(st.integers()), max_size=5),
                        "datatype": st.sampled_from([*V2_TO_NUMPY, "BYTES", "FP64"]) | values(st.integers()),
                        "parameters": st.fixed_dictionaries({"binary_data_size": dims(st.integers())})
                        | values(st.integers()),
                    }
                )
            ),
        )
    header: dict = {"inputs": specs}
    for key in (
        [] if clean else draw(st.lists(st.sampled_from(["parameters", "outputs", "id"]), max_size=3, unique=True))
    ):
        header[key] = draw(
            values(st.integers())
            | st.dictionaries(
                st.sampled_from(["lambda", "cost_source", "output_dtype", "binary_data_output", "x"]),
                values(st.integers()),
                max_size=3,
            )
        )
    head = json.dumps(header).encode()
    tail = b"".join(tails) + (b"" if clean else draw(st.sampled_from([b"", b"", b"\0" * 3])))
    length = (
        str(len(head))
        if clean
        else draw(st.sampled_from([str(len(head))] * 4 + [None, "", "-1", "abc", str(len(head) + len(tail) + 1), "0"]))
    )
    return (head + tail if length != "0" else head), length


# -- properties -------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_random_bytes_are_refused_with_a_4xx(apis, fmt, n):
    @fuzz(n)
    @given(st.binary(max_size=512) | st.just(b"[" * 50_000) | st.just(b"\x91" * 50_000))
    def check(body):
        assert outcome(lambda: run_v1(apis["wote"], body, fmt)) != "ok"

    check()


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("model", ["wote", "resworld"])
@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_mutated_v1_requests_run_or_get_a_4xx(apis, model, fmt, n):
    seen = set()

    @fuzz(n)
    @given(mutated_v1(model, fmt))
    def check(body):
        seen.add(outcome(lambda: run_v1(apis[model], body, fmt)))

    check()
    assert "ok" in seen and len(seen) > 2, seen  # the strategy reaches both accepted and several refused kinds


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("model", ["wote", "resworld"])
def test_mutated_v2_requests_run_or_get_a_4xx(apis, model, n):
    seen = set()

    @fuzz(n)
    @given(v2_bodies(model))
    def check(case):
        body, length = case
        seen.add(outcome(lambda: run_v2(apis[model], body, length)))

    check()
    assert "ok" in seen and len(seen) > 1, seen


@pytest.mark.parametrize("n", SIZES)
def test_huge_declared_shapes_are_refused_before_any_allocation(apis, n):
    @fuzz(n)
    @given(
        st.lists(st.integers(1, 2**40), min_size=1, max_size=6).filter(
            lambda s: int(np.prod(s, dtype=object)) * 4 > LIMIT
        ),
        st.sampled_from([codec.MSGPACK, codec.JSON]),
        st.booleans(),
    )
    def check(shape, fmt, v2):
        if v2:
            head = json.dumps(
                {
                    "inputs": [
                        {"name": "bev", "shape": shape, "datatype": "FP32", "parameters": {"binary_data_size": 16}}
                    ]
                }
            ).encode()
            call = lambda: run_v2(apis["wote"], head + b"\0" * 16, str(len(head)))  # noqa: E731
        else:
            data = b"\0" * 16 if fmt == codec.MSGPACK else base64.b64encode(b"\0" * 16).decode()
            obj = {"inputs": {"bev": {"dtype": "float32", "shape": shape, "data": data}}}
            body = msgpack.packb(obj, use_bin_type=True) if fmt == codec.MSGPACK else json.dumps(obj).encode()
            call = lambda: run_v1(apis["wote"], body, fmt)  # noqa: E731
        tracemalloc.start()
        try:
            assert outcome(call) == "413"
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 256 << 10, peak  # refused from the header: well under the 1 MiB limit was ever allocated

    check()
