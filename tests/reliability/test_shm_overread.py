"""Shared-memory over-reads: a small request naming huge ranges of a registered (sparse) region costs nothing.

A 249-byte body can name three inputs of 1 GiB each over a 3 GiB sparse object: every name, dtype and shape is
checked before a byte is read, and the bytes one request may read are capped (PLANS_MAX_SHM_READ_BYTES, else
PLANS_MAX_BODY_BYTES); a large read asked for on the event loop is done in a worker thread instead. References:
tracemalloc for "nothing allocated", the kernel's peak RSS of a real `plans-serve`, the thread each read ran on,
and the inline answer for the same arrays. Register bodies: strict JSON, each refusal a 400 naming the field.
"""

from __future__ import annotations

import asyncio
import json
import os
import threading
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench import hostile
from bench import server as bench_server
from service import codec
from service.app import create_app
from service.decode_pool import DecodePool
from service.errors import ApiError
from service.protocol.request import Request
from service.protocol.v1 import from_v1
from service.protocol.v2 import from_v2
from service.shm import Lease, Registry
from service.shm_region import SHM_DIR, Region
from tests.helpers.parameters import Recorded
from tests.helpers.shm import REGISTER, unique
from tests.helpers.tiny import make_inputs, make_settings
from tests.reliability.test_hostile import peak_rss, reset_peak_rss

GIB = 1 << 30
SPARSE = 3 * GIB + (1 << 20)  # the object's size: three 1 GiB ranges and room for a real request's inputs
UNKNOWN = ("x1", "x2", "x3")
ALLOCATED = 256 << 10  # what refusing one of these requests may allocate, at most (tracemalloc's peak)


def decode_v1(body: bytes, fmt: str, max_bytes: int, lease: Lease) -> Request:
    """The v1 decoder, parameters recorded rather than checked (these tests are about the regions)."""
    return from_v1(body, fmt, None, Recorded(), max_bytes, lease)


def parse_infer(body: bytes, header_length: str | None, max_bytes: int, lease: Lease) -> Request:
    """The V2 decoder, parameters recorded rather than checked."""
    return from_v2(body, header_length, Recorded(), max_bytes, lease)


@pytest.fixture(scope="module")
def sparse() -> Iterator[str]:
    """A 3 GiB shared-memory object with no page written (tmpfs keeps it sparse: it costs nothing)."""
    key = unique("sparse")
    fd = os.open(SHM_DIR / key, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.ftruncate(fd, SPARSE)
    finally:
        os.close(fd)
    yield key
    (SHM_DIR / key).unlink()


@pytest.fixture
def registry(tmp_path: Path, sparse: str) -> Iterator[Registry]:
    regions = Registry(directory=tmp_path / "shm")
    regions.register("big", {"key": "/" + sparse, "byte_size": SPARSE})
    yield regions
    regions.close()


def v1_body(names: tuple[str, ...], size: int = GIB, fmt: str = codec.JSON) -> bytes:
    inputs = {n: {"dtype": "uint8", "shape": [size], "shm": "big", "offset": i * size} for i, n in enumerate(names)}
    return json.dumps({"inputs": inputs}).encode() if fmt == codec.JSON else msgpack.packb({"inputs": inputs})


def v2_body(names: tuple[str, ...], size: int = GIB) -> bytes:
    where = {"shared_memory_region": "big", "shared_memory_byte_size": size}
    specs = [
        {"name": n, "shape": [size], "datatype": "UINT8", "parameters": where | {"shared_memory_offset": i * size}}
        for i, n in enumerate(names)
    ]
    return json.dumps({"inputs": specs}).encode()


def refused(decode, *args) -> tuple[ApiError, int]:
    """The ApiError a decode raises, and the peak bytes allocated meanwhile."""
    tracemalloc.start()
    try:
        with pytest.raises(ApiError) as caught:
            decode(*args)
        return caught.value, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("fmt", [codec.JSON, codec.MSGPACK])
def test_v1_three_unknown_1gib_inputs_are_a_400_with_nothing_allocated(registry, fmt):
    body = v1_body(UNKNOWN, fmt=fmt)
    assert len(body) < 300  # the probe's request was 249 bytes
    with Lease(registry) as lease:
        error, peak = refused(decode_v1, body, fmt, 64 << 20, lease)
        assert lease.read_bytes == 0
    assert error.status == 400 and error.message.startswith("inputs.x1: unknown input"), error.message
    assert peak < ALLOCATED, f"{peak} bytes allocated to refuse it"


def test_v2_three_unknown_1gib_inputs_are_a_400_with_nothing_allocated(registry):
    body = v2_body(UNKNOWN)
    assert len(body) < 600  # V2 spells each range out at length
    with Lease(registry) as lease:
        error, peak = refused(parse_infer, body, None, 64 << 20, lease)
        assert lease.read_bytes == 0
    assert error.status == 400 and error.message.startswith("inputs.x1: unknown input"), error.message
    assert peak < ALLOCATED, f"{peak} bytes allocated to refuse it"


def test_known_names_past_the_read_cap_are_a_413_naming_the_input_and_the_setting(registry):
    names = ("bev", "ego", "style")
    for decode, body, field in (
        (decode_v1, v1_body(names), "inputs.bev.shm"),
        (parse_infer, v2_body(names), "inputs.bev.parameters.shared_memory_region"),
    ):
        with Lease(registry) as lease:
            args = (body, codec.JSON) if decode is decode_v1 else (body, None)
            error, peak = refused(decode, *args, 64 << 20, lease)
        assert error.status == 413 and error.message.startswith(field), error.message
        assert "PLANS_MAX_SHM_READ_BYTES" in error.message and peak < ALLOCATED


def test_the_cap_counts_every_input_of_a_request_together(registry):
    registry.max_read_bytes = 1 << 20
    body = v1_body(("bev", "ego"), size=600 << 10)  # each under the cap, together over it
    with Lease(registry) as lease:
        error, _ = refused(decode_v1, body, codec.JSON, 64 << 20, lease)
        assert lease.read_bytes == 600 << 10  # the first read, not the second
    assert error.status == 413 and error.message.startswith("inputs.ego.shm"), error.message


def test_a_large_read_of_a_small_body_runs_off_the_event_loop_and_a_small_one_inline(registry, monkeypatch):
    registry.offload_bytes = 64 << 10
    reads: list[tuple[int, int]] = []  # (bytes, thread)
    plain = Region.read

    def spy(self, field, offset, size):
        reads.append((size, threading.get_ident()))
        return plain(self, field, offset, size)

    monkeypatch.setattr(Region, "read", spy)
    inputs = {  # one small input, then one large
        "ego": {"dtype": "uint8", "shape": [1 << 10], "shm": "big", "offset": 0},
        "bev": {"dtype": "uint8", "shape": [1 << 20], "shm": "big", "offset": 1 << 10},
    }
    body = json.dumps({"inputs": inputs}).encode()

    async def decode() -> tuple[int, dict]:
        pool = DecodePool(threshold_bytes=1 << 20, concurrency=1)  # the body alone would decode inline
        with Lease(registry) as lease:
            request = await pool.run(len(body), decode_v1, body, codec.JSON, 64 << 20, lease, lease=lease)
            return threading.get_ident(), {n: a.copy() for n, a in request.arrays.items()}

    loop_thread, arrays = asyncio.run(decode())
    assert [a.size for a in arrays.values()] == [1 << 10, 1 << 20] and not any(a.any() for a in arrays.values())
    large = [thread for size, thread in reads if size == 1 << 20]
    assert large and all(thread != loop_thread for thread in large), reads  # the 1 MiB read: in a thread only
    assert (1 << 10, loop_thread) in reads  # the first, inline run read the small input on the loop


# -- a real plans-serve ------------------------------------------------------------------------------------------
ENV = {"PLANS_MODELS": "wote", "PLANS_SHARED_MEMORY": "true", "PLANS_THREADS": "1", "PLANS_GRPC_PORT": "0"}


def zeros_request(tiny) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """Arrays of zeros shaped as a wote request, and their references into the (unwritten, so zero) object."""
    arrays = {n: np.zeros_like(a) for n, a in make_inputs(tiny.configs["wote"], batch=1).items()}
    offset, refs = 3 * GIB, {}
    for name, arr in arrays.items():
        refs[name] = {"shm": "big", "offset": offset, "dtype": arr.dtype.name, "shape": list(arr.shape)}
        offset += arr.nbytes
    return arrays, refs


def test_a_real_server_refuses_3_gib_of_unknown_inputs_without_growing_and_still_reads_the_region(
    tiny, tmp_path, sparse
):
    arrays, refs = zeros_request(tiny)
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", ENV) as srv:
        r = httpx.post(srv.url + REGISTER.format("big"), json={"key": "/" + sparse, "byte_size": SPARSE}, timeout=30)
        assert r.status_code == 200, r.text
        with httpx.Client(base_url=srv.url, timeout=60) as client:
            client.get("/v2/health/ready")
            base = reset_peak_rss(srv.proc.pid)
            v1 = client.post("/v1/models/wote/predict", content=v1_body(UNKNOWN), headers={"Content-Type": codec.JSON})
            v2 = client.post(
                "/v2/models/wote/infer", content=v2_body(UNKNOWN), headers={"Content-Type": "application/json"}
            )
            grown = peak_rss(srv.proc.pid) - base
            for answer in (v1, v2):
                assert answer.status_code == 400 and answer.json()["error"].startswith("inputs.x1: unknown input")
            assert grown < 64 << 20, f"peak RSS grew {grown >> 20} MiB"
            kind = hostile.shm_overread("wote", "/plans_", "")  # the soak's kind: registers and drops its own object
            status, body, seconds = asyncio.run(kind.exchange(bench_server.HOST, srv.port, kind.data, 60.0))
            assert hostile.judge(kind, status, hostile.error_of(body), seconds) is None, (status, body[:300])
            assert [r["name"] for r in client.get("/v2/systemsharedmemory/status").json()] == ["big"]  # its own: gone
            by_shm = client.post("/v1/models/wote/predict", json={"inputs": refs})
            inline = client.post(
                "/v1/models/wote/predict",
                content=msgpack.packb(
                    {"inputs": {n: codec.encode_tensor(a, codec.MSGPACK) for n, a in arrays.items()}}
                ),
                headers={"Content-Type": codec.MSGPACK},
            )
    assert by_shm.status_code == 200 and inline.status_code == 200, (by_shm.text[:300], inline.text[:300])
    got = codec.decode_outputs(by_shm.json()["outputs"])
    want = codec.decode_outputs(msgpack.unpackb(inline.content)["outputs"])
    np.testing.assert_array_equal(got["fused_scores"], want["fused_scores"])


# -- register bodies -----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shm_client(tiny) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(tiny, shared_memory=True, models=["wote"]))) as c:
        yield c


@pytest.mark.parametrize(
    "body,text",
    [
        (b"[" * 4000, "body: not valid JSON (RecursionError"),
        (b'{"key": "/plans_a", "key": "/plans_b", "byte_size": 8}', "body: key 'key' given twice"),
        (b'{"key": "/plans_a", "byte_size": 8, "mode": "rw"}', "body.mode: unknown field"),
        (b'{"key": "/plans_a", "byte_size": 8, "offset": 0, "offset": 4}', "body: key 'offset' given twice"),
        (b"\xff\xfe{}", "body: not valid JSON"),
    ],
    ids=["deep-brackets", "key-twice", "unknown-field", "offset-twice", "not-utf8"],
)
def test_a_malformed_register_body_is_a_400_naming_the_field(shm_client, body, text):
    r = shm_client.post(REGISTER.format("r"), content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and r.json()["error"].startswith(text), r.text[:300]
    assert shm_client.get("/v2/systemsharedmemory/status").json() == []  # nothing registered by any of them
