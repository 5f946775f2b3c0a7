"""gRPC as strict as HTTP (issue 22, items 3 and 4): bounded decoding off the event loop, one admission for both.

References: protobuf's own parser (tritonclient's copy of Triton's proto) for what a message within the bounds
holds; the kernel's peak RSS (`VmHWM` after `clear_refs`) and tracemalloc for memory; a coroutine on the server's
own loop for its lag. The servers run in this process (their loop, budget and heap are looked at directly); the
calls are sent from a subprocess, so that neither the client's GIL nor its memory is counted as the server's.
"""

from __future__ import annotations

import asyncio
import gc
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc.service_pb2 as triton_pb2

from service.errors import ApiError
from service.grpc import wire
from service.grpc.admission import READ_SLOTS
from service.grpc.server import SERVICERS
from tests.helpers.engine import held_engine
from tests.helpers.grpc_pair import V2, serve_both
from tests.helpers.net import Upload
from tests.helpers.tiny import make_inputs
from tests.reliability.test_hostile import peak_rss, reset_peak_rss

MIB = 1 << 20
INFER = "/inference.GRPCInferenceService/ModelInfer"
CLIENT = """
import asyncio, hashlib, json, sys, time
import grpc
from tritonclient.grpc.service_pb2 import ModelInferResponse
addr, file, calls, timeout, cancel = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
body = open(file, "rb").read()
UNLIMITED = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]

async def one(channel, i):
    start = time.perf_counter()
    call = channel.unary_unary("/inference.GRPCInferenceService/ModelInfer")(body, timeout=timeout)
    if cancel == "half" and i % 2:
        await asyncio.sleep(timeout / 2)
        call.cancel()
    try:
        answer = await call
        outputs = b"".join(ModelInferResponse.FromString(answer).raw_output_contents)  # not its timing
        code, text = "OK", hashlib.sha256(outputs).hexdigest()
    except asyncio.CancelledError:
        code, text = "CANCELLED", ""
    except grpc.aio.AioRpcError as exc:
        code, text = exc.code().name, exc.details() or ""
    print(json.dumps([code, text, time.perf_counter() - start]), flush=True)

async def main():
    async with grpc.aio.insecure_channel(addr, options=UNLIMITED) as channel:
        await asyncio.gather(*(one(channel, i) for i in range(calls)))

asyncio.run(main())
"""


class Calls:
    """`calls` concurrent ModelInfer calls of one message from a subprocess; its answers collected as they come."""

    def __init__(self, addr: str, message: bytes, tmp: Path, calls: int = 1, timeout_s: float = 60, cancel=""):
        file = tmp / f"message-{calls}"
        file.write_bytes(message)
        args = [sys.executable, "-c", CLIENT, addr, str(file), str(calls), str(timeout_s), cancel or "none"]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
        self.answers: list[tuple[str, str, float]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.answers.append(tuple(json.loads(line)))

    def wait(self, timeout_s: float = 120) -> list[tuple[str, str, float]]:
        self.proc.wait(timeout=timeout_s)
        self._thread.join(timeout=10)
        return self.answers


def infer_message(arrays: dict[str, np.ndarray], model: str = "wote") -> bytes:
    """A ModelInferRequest carrying `arrays` as raw contents, serialized by protobuf."""
    request = triton_pb2.ModelInferRequest(model_name=model)
    for name, arr in arrays.items():
        request.inputs.add(name=name, datatype=V2[arr.dtype.name], shape=list(arr.shape))
        request.raw_input_contents.append(arr.tobytes())
    return request.SerializeToString()


def varint(value: int) -> bytes:
    return bytes(wire._encode_varint(value))


def field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return varint(number << 3 | 2) + varint(len(payload)) + payload


# -- the bombs, against a real plans-serve -----------------------------------------------------------------------
def field_bomb(size: int) -> bytes:
    """`size` bytes of 2-byte fields: empty `model_name`s, each a field protobuf (and the old split) walks."""
    return b"\x0a\x00" * (size // 2)


def nested_bomb(size: int) -> bytes:
    """One input whose InferInputTensor is `size` bytes of 2-byte fields (empty names)."""
    return field(1, b"wote") + field(5, b"\x0a\x00" * (size // 2))


def int64_zeros(n: int) -> bytes:
    """One INT64 input of shape [n] sent as `n` packed int64_contents zeros (one byte each)."""
    head = field(1, b"bev") + field(2, b"INT64") + field(3, varint(n))
    return field(1, b"wote") + field(5, head + field(5, field(3, b"\0" * n)))


class LoopLag:
    """The longest stall of the server's event loop while the block runs: a coroutine on that loop sleeps 2 ms
    at a time and keeps how late it wakes (the loop's own view; no client thread or socket in between)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop, self.worst, self._stop = loop, 0.0, threading.Event()

    async def _watch(self) -> None:
        while not self._stop.is_set():
            start = self.loop.time()
            await asyncio.sleep(0.002)
            self.worst = max(self.worst, self.loop.time() - start - 0.002)

    def __enter__(self) -> LoopLag:
        self._future = asyncio.run_coroutine_threadsafe(self._watch(), self.loop)
        time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.05)
        self._stop.set()
        self._future.result(timeout=10)


def raw_message(size: int) -> bytes:
    """`size` bytes: one raw_input_contents entry and nothing else (NOT_FOUND once read: it names no model)."""
    return field(7, b"\0" * (size - 6))  # within 6 bytes of `size`: the tag and the length


@pytest.fixture(scope="module")
def big(tiny):
    """A server in this process taking messages up to 64 MiB: (gRPC address, its event loop)."""
    with serve_both(tiny, models=["wote"], max_body_bytes=64 * MIB) as (_, addr):
        yield addr, servicer_of(addr).runtime.models["wote"].batcher._loop  # the loop the app (and gRPC) runs on


@pytest.mark.parametrize(
    "message,code,names",
    [
        (field_bomb(64 * MIB - 64), "INVALID_ARGUMENT", "protobuf fields"),
        (nested_bomb(64 * MIB - 64), "INVALID_ARGUMENT", "inputs[0]"),
        (int64_zeros(60_000_000), "RESOURCE_EXHAUSTED", "inputs.bev.contents.int64_contents"),
    ],
    ids=["64MiB-of-2-byte-fields", "an-input-of-2-byte-fields", "60M-int64-zeros"],
)
def test_a_bomb_is_refused_naming_the_field_without_stalling_or_ballooning(big, tmp_path, message, code, names):
    """The loop stalls no more (1.5x + 100 ms) than for a plain message of the same size, measured just before:
    grpcio itself copies a message into bytes on the loop (about 0.4 s for 63 MiB on this busy machine), the bounds
    add nothing that grows with the fields (89 s before them). Peak RSS grows by at most 3x the message."""
    addr, loop = big
    plain, base = [], 0.0
    for _ in range(2):  # the worst of two: this machine is shared
        with LoopLag(loop) as baseline:
            plain += [code for code, _, _ in Calls(addr, raw_message(len(message)), tmp_path).wait()]
        base = max(base, baseline.worst)
    before = reset_peak_rss(os.getpid())
    with LoopLag(loop) as lag:
        ((got, text, seconds),) = Calls(addr, message, tmp_path).wait()
    growth = peak_rss(os.getpid()) - before
    assert plain == ["NOT_FOUND"] * 2 and got == code and names in text, (plain, got, text)
    assert lag.worst < 1.5 * base + 0.1, f"loop stalled {lag.worst * 1e3:.0f} ms, {base * 1e3:.0f} for a plain one"
    assert seconds < 5, f"answered after {seconds:.1f} s"  # 89 s before the bounds
    assert growth <= 3 * len(message), f"peak RSS grew {growth / MIB:.0f} MiB for a {len(message) / MIB:.0f} MiB call"


# -- the bounds refuse bombs, not valid requests (protobuf is the reference) -------------------------------------
def test_a_request_at_the_bounds_splits_as_protobuf_reads_it():
    """Nine inputs of rank 8 with parameters, and 2M typed values in all: accepted, and equal to protobuf's parse."""
    request = triton_pb2.ModelInferRequest(model_name="wote", id="x" * 1000)
    for key in ("cost_source", "lam", "outputs", "timeout", "priority", "binary_data_output"):
        request.parameters[key].string_param = "learned"
    for i in range(9):
        tensor = request.inputs.add(name=f"in{i}", datatype="FP32", shape=[1] * 8)
        tensor.parameters["note"].string_param = "n"
        if i == 0:
            tensor.contents.fp32_contents.extend(np.arange(2**21, dtype=np.float32).tolist())  # the bound exactly
        else:
            request.raw_input_contents.append(bytes(4))
        request.outputs.add(name=f"out{i}")
    message = request.SerializeToString()
    ours, raws = wire.split_request(message)
    assert [bytes(r) for r in raws] == list(request.raw_input_contents)
    del request.raw_input_contents[:]
    assert triton_pb2.ModelInferRequest.FromString(ours.SerializeToString()) == request
    request.inputs[1].contents.uint_contents.append(7)  # one typed value more
    with pytest.raises(ApiError) as info:
        wire.split_request(request.SerializeToString())
    assert info.value.status == 413 and info.value.message.startswith("inputs.in1.contents.uint_contents")


@pytest.mark.parametrize(
    "message,status,start",
    [
        (field(1, b"wote") + field(5, field(3, varint(1) * 17)), 400, "inputs[0].shape"),
        (field(1, b"wote") + field(4, b"\x0a\x00" * (MIB // 2 + 1)), 413, "body: 1048588 bytes of fields besides"),
        (b"\x0a\x00" * 1025, 400, "body: more than 1024 protobuf fields"),
    ],
    ids=["17-dimensions", "over-1MiB-of-metadata", "1025-fields"],
)
def test_each_bound_is_a_4xx_naming_what_it_caps(message, status, start):
    assert triton_pb2.ModelInferRequest.FromString(message) is not None  # protobuf itself would take it
    with pytest.raises(ApiError) as info:
        wire.split_request(message)
    assert info.value.status == status and info.value.message.startswith(start), info.value.message


# -- one admission for HTTP and gRPC (a server in this process: its budget and memory are looked at directly) -----
def port_of(addr: str) -> int:
    return int(addr.rsplit(":", 1)[1])


def servicer_of(grpc_addr: str):
    """The servicer of the running server in this process on `grpc_addr` (a stopped one may linger on its port)."""
    port = port_of(grpc_addr)
    return next(s for s in list(SERVICERS.values()) if s.runtime.settings.grpc_port == port and not s.stopping)


def budget_of(grpc_addr: str):
    """The admission budget of the server in this process listening on `grpc_addr`."""
    return servicer_of(grpc_addr).intake.budget


def wait_until(condition, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def big_request(tiny, nbytes: int) -> bytes:
    """A valid wote call of about `nbytes`: B=2 with a large semantic raster (uint8)."""
    arrays = make_inputs(tiny.configs["wote"], batch=2, seed=5)
    arrays["semantic"] = np.zeros((2, 2560, nbytes // (2 * 2560)), np.uint8)
    return infer_message(arrays)


def test_a_flood_is_admitted_up_to_the_budget_and_the_rest_refused(tiny, tmp_path, monkeypatch):
    """100 concurrent 20 MB calls, budget 96 MiB: those admitted fit it (the engine holds them), every other one
    is UNAVAILABLE naming the setting, peak RSS stays bounded by the budget (below), and all is given back."""
    budget_bytes, calls = 96 * MIB, 100
    message = big_request(tiny, 20_480_000)
    settings = {"max_body_bytes": 24 * MIB, "max_inflight_bytes": budget_bytes, "request_timeout_s": 120.0}
    with serve_both(tiny, models=["wote"], **settings) as (_, addr):
        budget = budget_of(addr)
        with held_engine(monkeypatch) as (_, release):
            before = reset_peak_rss(os.getpid())
            flood = Calls(addr, message, tmp_path, calls=calls)
            wait_until(lambda: len(flood.answers) + budget.requests == calls and budget.requests > 0)
            admitted, held = budget.requests, budget.bytes
            growth = peak_rss(os.getpid()) - before
            release.set()
            answers = flood.wait()
        alone = triton_pb2.ModelInferResponse.FromString(grpc_call(addr, message))  # the same call, after the flood
        reference = hashlib.sha256(b"".join(alone.raw_output_contents)).hexdigest()
        wait_until(lambda: budget.requests == 0)
        assert budget.bytes == 0
    refused = [a for a in answers if a[0] != "OK"]
    assert 1 <= admitted <= budget_bytes // len(message) and held == admitted * len(message)
    assert len(refused) == calls - admitted
    assert all(code == "UNAVAILABLE" and "PLANS_MAX_INFLIGHT_BYTES" in text for code, text, _ in refused), refused[0]
    assert {text for code, text, _ in answers if code == "OK"} == {reference}
    # the admitted messages, their batch's copy of them, and what grpcio holds while it reads (its slices, a
    # bytearray, the bytes: three copies, READ_SLOTS reads at once); unbounded, 100 calls held 2 GB and more
    bound = 2 * budget_bytes + READ_SLOTS * 3 * 24 * MIB
    assert growth <= bound, f"peak RSS grew {growth / MIB:.0f} MiB, over {bound // MIB} (budget {budget_bytes // MIB})"


def test_http_and_grpc_share_one_budget(tiny, tmp_path, monkeypatch):
    """An HTTP upload holding most of the byte budget leaves no room to read a gRPC message, and gRPC calls in
    flight count against the request limit that HTTP requests meet."""
    message = infer_message(make_inputs(tiny.configs["wote"], batch=1))
    settings = {"models": ["wote"], "max_body_bytes": 4 * MIB, "max_inflight_bytes": 6 * MIB, "max_connections": 2}
    with serve_both(tiny, **settings) as (http, addr):
        budget = budget_of(addr)
        upload = Upload(int(http.rsplit(":", 1)[1]), b"\0" * (3 * MIB))
        upload.send(len(upload.head))  # headers only: 3 MiB declared and held (4 more do not fit)
        wait_until(lambda: budget.requests == 1)
        ((code, text, _),) = Calls(addr, message, tmp_path).wait()
        assert code == "UNAVAILABLE" and "PLANS_MAX_INFLIGHT_BYTES" in text, text
        upload.sock.close()
        wait_until(lambda: budget.requests == 0)
        with held_engine(monkeypatch) as (_, release):
            calls = Calls(addr, message, tmp_path, calls=2)
            wait_until(lambda: budget.requests == 2)
            answer = httpx.post(f"http://{http}/v1/models/wote/predict", content=b"\x80")
            release.set()
            assert [code for code, _, _ in calls.wait()] == ["OK", "OK"]
        assert answer.status_code == 503 and "PLANS_MAX_CONNECTIONS" in answer.json()["error"]
        wait_until(lambda: budget.requests == 0)
        assert budget.bytes == 0


def test_cancelled_calls_give_back_their_budget_and_memory(tiny, tmp_path, monkeypatch):
    """200 calls queued behind a held engine, half cancelled by the client and half past their deadline: once
    they end, the budget is empty and, within seconds, the Python heap holds none of their messages (tracemalloc:
    at most one, 1 MB, of the 200 MB they brought)."""
    message = big_request(tiny, 1_000_000)
    with serve_both(tiny, models=["wote"], max_inflight_bytes=1 << 30) as (_, addr):
        budget = budget_of(addr)
        grpc_call(addr, message)  # warm: the first call's allocations are not the storm's
        gc.collect()
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            with held_engine(monkeypatch) as (entered, release):
                answers = Calls(addr, message, tmp_path, calls=200, timeout_s=2.0, cancel="half").wait()
                release.set()
            wait_until(lambda: budget.requests == 0)
            deadline, kept = time.monotonic() + 10, None
            while kept is None or kept >= 2 * len(message) and time.monotonic() < deadline:
                time.sleep(0.1)  # the cancelled handlers' tasks end a few loop turns after their calls
                gc.collect()
                kept = tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()
    assert {code for code, _, _ in answers} <= {"CANCELLED", "DEADLINE_EXCEEDED", "OK"}, answers[:3]
    assert budget.bytes == 0
    assert kept < 2 * len(message), f"{kept / MIB:.1f} MiB still held after 200 calls of {len(message) / MIB:.1f}"


def grpc_call(addr: str, message: bytes) -> bytes:
    with grpc.insecure_channel(addr, options=[("grpc.max_receive_message_length", -1)]) as channel:
        return channel.unary_unary(INFER)(message, timeout=60)
