"""Shared memory over gRPC holds to the HTTP rules: output regions are checked and leased when ModelInfer is parsed
(before any inference), a call's regions stay leased while its batch runs (past its deadline too), unregistering a
region in use is FAILED_PRECONDITION (HTTP's 409), and the shared-memory RPCs need PLANS_SHM_TOKEN when it is set.
The answers placed in regions are checked against the same call with raw tensors.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
import tritonclient.utils.shared_memory as triton_shm

from service.engine import Engine
from tests.helpers.engine import held_engine
from tests.helpers.grpc_pair import V2, grpc_failure, serve_both, tensors
from tests.helpers.shm import REGISTER, unique
from tests.helpers.tiny import make_inputs

SHM_TOKEN = "a-grpc-shared-memory-token"
SHM = {"plans-shm-token": SHM_TOKEN}  # the metadata key: HTTP's Plans-Shm-Token header, lower case
FILL = 0xAB  # what an output region holds before any output is placed in it
OUTPUT = "cost_map"


@pytest.fixture(scope="module")
def pair(tiny):
    """Shared memory on behind its own token, wote only: (HTTP host:port, gRPC host:port)."""
    with serve_both(tiny, shared_memory=True, shm_token=SHM_TOKEN, models=["wote"]) as both:
        yield both


@pytest.fixture(scope="module")
def call(tiny, pair):
    """A request's arrays and the raw gRPC answer's OUTPUT: the reference for the answers placed in regions."""
    arrays = make_inputs(tiny.configs["wote"], batch=2, seed=61)
    want = tg.InferenceServerClient(pair[1]).infer("wote", tensors(tg, arrays), client_timeout=30).as_numpy(OUTPUT)
    return arrays, want


@contextmanager
def regions(client: tg.InferenceServerClient, **sizes: int) -> Iterator[dict[str, object]]:
    """POSIX objects of these sizes, filled with FILL and registered under their names over gRPC; gone afterwards."""
    handles = {}
    try:
        for name, size in sizes.items():
            key = "/" + unique(name)
            handles[name] = triton_shm.create_shared_memory_region(name, key, size)
            triton_shm.set_shared_memory_region(handles[name], [np.full(size, FILL, np.uint8)])
            client.register_system_shared_memory(name, key, size, headers=SHM)
        yield handles
    finally:
        for name in handles:
            try:
                client.unregister_system_shared_memory(name, headers=SHM)
            except Exception:  # noqa: BLE001  (a test that failed may leave it held: removing the object is enough)
                pass
            triton_shm.destroy_shared_memory_region(handles[name])


def shm_inputs(arrays: dict[str, np.ndarray], region: str) -> list[tg.InferInput]:
    """The inputs as references into `region`, back to back from offset 0 (after `put`)."""
    out, offset = [], 0
    for name, arr in arrays.items():
        tensor = tg.InferInput(name, list(arr.shape), V2[arr.dtype.name])
        tensor.set_shared_memory(region, arr.nbytes, offset)
        out.append(tensor)
        offset += arr.nbytes
    return out


def put(handle: object, arrays: dict[str, np.ndarray]) -> None:
    triton_shm.set_shared_memory_region(handle, [np.ascontiguousarray(a) for a in arrays.values()])


def placed(region: str, size: int, offset: int = 0) -> list[tg.InferRequestedOutput]:
    out = tg.InferRequestedOutput(OUTPUT)
    out.set_shared_memory(region, size, offset)
    return [out]


@pytest.fixture
def engine_calls(monkeypatch) -> list[int]:
    """The batch size of every engine call from now on (the server runs in this process)."""
    calls, original = [], Engine.run

    def run(self, feeds, outputs=None, wide=False):
        calls.append(len(next(iter(feeds.values()))))
        return original(self, feeds, outputs, wide)

    monkeypatch.setattr(Engine, "run", run)
    return calls


def test_an_output_region_unregistered_or_too_small_is_refused_before_any_inference(pair, call, engine_calls):
    arrays, want = call
    client = tg.InferenceServerClient(pair[1])
    field = f"outputs.{OUTPUT}.parameters.shared_memory_region"
    with regions(client, small=64):
        code, message = grpc_failure(
            lambda: client.infer("wote", tensors(tg, arrays), outputs=placed("never_registered", want.nbytes))
        )
        assert code == "INVALID_ARGUMENT" and message.startswith(field) and "'never_registered'" in message
        code, message = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays), outputs=placed("small", 4096)))
        assert code == "INVALID_ARGUMENT" and message.startswith(field)
        assert "offset 0 + 4096 bytes runs past region 'small' of 64 bytes" in message
        code, message = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays), outputs=placed("small", 8, 60)))
        assert code == "INVALID_ARGUMENT" and "offset 60 + 8 bytes" in message
    assert engine_calls == []  # all three refused while parsed: nothing reached an engine


def test_an_output_region_that_fits_gets_the_raw_answer(pair, call):
    arrays, want = call
    client = tg.InferenceServerClient(pair[1])
    with regions(client, inp=sum(a.nbytes for a in arrays.values()), out=want.nbytes + 16) as handles:
        put(handles["inp"], arrays)
        reply = client.infer("wote", shm_inputs(arrays, "inp"), outputs=placed("out", want.nbytes, 16))
        assert reply.get_response().raw_output_contents == [b""]  # Triton's empty entry for a placed output
        got = triton_shm.get_contents_as_numpy(handles["out"], np.float32, want.shape, 16)
        np.testing.assert_array_equal(got, want)
        head = triton_shm.get_contents_as_numpy(handles["out"], np.uint8, (16,))
        assert (head == FILL).all()  # nothing written before the requested offset


def refused_unregister(client: tg.InferenceServerClient, name: str) -> str:
    code, message = grpc_failure(lambda: client.unregister_system_shared_memory(name, headers=SHM))
    assert code == "FAILED_PRECONDITION", (code, message)
    return message


def test_unregistering_a_region_that_a_grpc_call_holds_is_refused(pair, call, monkeypatch):
    """Inputs and outputs alike, by name and all at once, while the call's batch is in the engine; the call
    then finishes with the raw answer, and the regions can go."""
    arrays, want = call
    client = tg.InferenceServerClient(pair[1])
    with regions(client, inp=sum(a.nbytes for a in arrays.values()), out=want.nbytes) as handles:
        put(handles["inp"], arrays)
        results: list[tuple[object, object]] = []
        with held_engine(monkeypatch) as (entered, release):
            client.async_infer(
                "wote",
                shm_inputs(arrays, "inp"),
                outputs=placed("out", want.nbytes),
                callback=lambda result, error: results.append((result, error)),
            )
            assert entered.wait(10)
            for name in ("inp", "out"):
                assert f"region {name!r} is in use" in refused_unregister(client, name)
            refused_unregister(client, "")  # every region: none is forgotten
            assert sorted(client.get_system_shared_memory_status(headers=SHM).regions) == ["inp", "out"]
            release.set()
            deadline = time.monotonic() + 10
            while not results and time.monotonic() < deadline:
                time.sleep(0.02)
        assert results and results[0][1] is None, results
        np.testing.assert_array_equal(triton_shm.get_contents_as_numpy(handles["out"], np.float32, want.shape), want)
        client.unregister_system_shared_memory("out", headers=SHM)  # the call is over: its lease with it


def test_the_lease_outlasts_a_deadline_that_passes_while_the_batch_runs(pair, call, monkeypatch):
    """Past the call's deadline its batch still reads the job: its regions stay leased until the batch is done;
    nothing is placed for a call that is gone."""
    arrays, want = call
    client = tg.InferenceServerClient(pair[1])
    before = _gone(pair[0])
    with regions(client, inp=sum(a.nbytes for a in arrays.values()), out=want.nbytes) as handles:
        put(handles["inp"], arrays)
        with held_engine(monkeypatch) as (entered, release):
            requested = placed("out", want.nbytes)
            code, _ = grpc_failure(
                lambda: client.infer("wote", shm_inputs(arrays, "inp"), outputs=requested, client_timeout=0.5)
            )
            assert code == "DEADLINE_EXCEEDED" and entered.is_set()
            _wait_for_499(pair[0], before)  # the server has ended the call: only the batch can hold the lease now
            refused_unregister(client, "out")
            refused_unregister(client, "inp")
            release.set()
            freed = _unregister_within(client, "out", 10)
        assert freed, "the batch finished but the lease stayed"
        assert (triton_shm.get_contents_as_numpy(handles["out"], np.uint8, (want.nbytes,)) == FILL).all()


def _gone(http: str) -> float:
    """The server's count of wote requests whose client went away (status 499)."""
    series = 'plans_request_total{model="wote",status="499"}'
    text = httpx.get(f"http://{http}/metrics", timeout=10).text
    return float(next((ln.split()[-1] for ln in text.splitlines() if ln.startswith(series)), 0.0))


def _wait_for_499(http: str, before: float) -> None:
    deadline = time.monotonic() + 10
    while _gone(http) <= before and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(http) == before + 1


def _unregister_within(client: tg.InferenceServerClient, name: str, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            client.unregister_system_shared_memory(name, headers=SHM)
            return True
        except Exception:  # noqa: BLE001  (FAILED_PRECONDITION while the batch still holds it)
            time.sleep(0.05)
    return False


def test_the_shared_memory_rpcs_need_the_shm_token(pair, call):
    """Missing or wrong: UNAUTHENTICATED naming the credential, never the region, key or token; as over HTTP."""
    http, addr = pair
    client = tg.InferenceServerClient(addr)
    key = "/" + unique("hidden")
    handle = triton_shm.create_shared_memory_region("hidden", key, 64)
    try:
        attempts = {
            "register": lambda h: client.register_system_shared_memory("hidden", key, 64, headers=h),
            "status": lambda h: client.get_system_shared_memory_status("hidden", headers=h),
            "unregister": lambda h: client.unregister_system_shared_memory("hidden", headers=h),
        }
        for what, rpc in attempts.items():
            for headers in (None, {"plans-shm-token": SHM_TOKEN[:-1]}, {"authorization": f"Bearer {SHM_TOKEN}"}):
                code, message = grpc_failure(lambda rpc=rpc, headers=headers: rpc(headers))
                assert code == "UNAUTHENTICATED", (what, headers, code, message)
                assert message.startswith("plans-shm-token:") and "PLANS_SHM_TOKEN" in message
                assert "hidden" not in message and SHM_TOKEN[:-1] not in message  # the key holds the name too
            if what == "register":  # refused three times: nothing registered
                assert _http_status(http) == []
            rpc(SHM)
            if what == "register":
                assert [r["name"] for r in _http_status(http)] == ["hidden"]
        assert _http_status(http) == []
        http_refused = httpx.post(f"http://{http}{REGISTER.format('hidden')}", json={"key": key, "byte_size": 64})
        assert http_refused.status_code == 401  # the HTTP routes refuse the same
    finally:
        triton_shm.destroy_shared_memory_region(handle)


def _http_status(http: str) -> list[dict]:
    answer = httpx.get(f"http://{http}/v2/systemsharedmemory/status", headers={"Plans-Shm-Token": SHM_TOKEN})
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_infer_naming_regions_needs_no_shm_token_as_over_http(pair, call):
    """The token guards the registry, not inference (HTTP's V2 infer does not ask for it either)."""
    arrays, want = call
    client = tg.InferenceServerClient(pair[1])
    with regions(client, inp=sum(a.nbytes for a in arrays.values())) as handles:
        put(handles["inp"], arrays)
        got = client.infer("wote", shm_inputs(arrays, "inp"), outputs=[tg.InferRequestedOutput(OUTPUT)])
        np.testing.assert_array_equal(got.as_numpy(OUTPUT), want)


def test_the_shm_token_is_compared_in_constant_time(pair, monkeypatch):
    """hmac.compare_digest on the bytes given and expected, right or wrong (the server runs in this process)."""
    from service import auth

    calls, real = [], auth.hmac.compare_digest

    def recording(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", recording)
    client = tg.InferenceServerClient(pair[1])
    wrong = "x" * len(SHM_TOKEN)
    assert grpc_failure(lambda: client.get_system_shared_memory_status(headers={"plans-shm-token": wrong}))[0] == (
        "UNAUTHENTICATED"
    )
    client.get_system_shared_memory_status(headers=SHM)
    assert calls == [(wrong.encode(), SHM_TOKEN.encode()), (SHM_TOKEN.encode(), SHM_TOKEN.encode())]
