"""A client that goes away before its answer is counted (status 499 in `plans_request_total`) and logged in one
line, with no traceback anywhere, and the server keeps serving: over HTTP mid-upload and while its batch runs
(real uvicorn, raw sockets), over gRPC when the call is cancelled or its deadline passes.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
from prometheus_client.parser import text_string_to_metric_families

from service.engine import Engine
from service.routes import v2 as v2_routes
from tests.helpers.engine import held_engine
from tests.helpers.grpc_pair import grpc_failure, serve_both, tensors
from tests.helpers.net import Upload, serve
from tests.helpers.reference import direct
from tests.helpers.shm import REGISTER, V2_TYPES, put, unique
from tests.helpers.tiny import TINY, make_inputs, make_settings
from tests.helpers.wire import MSG, msgpack_body, outputs_of

GONE = re.compile(r"^wote: client went away after (\d+) bytes, (.+); nothing sent$")


class Records(logging.Handler):
    """Every log record of the process while a test runs (the server runs in this process, on its own thread)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def gone(self) -> list[str]:
        return [r.getMessage() for r in self.records if "went away" in r.getMessage()]

    def problems(self) -> list[str]:
        """Records with a traceback, or at WARNING and above (a client going away is not a server problem)."""
        return [r.getMessage() for r in self.records if r.exc_info or r.levelno >= logging.WARNING]


@pytest.fixture
def logs() -> Iterator[Records]:
    """Records from the root logger and uvicorn's (which does not propagate), the service's from INFO up."""
    handler, plans = Records(), logging.getLogger("plans")
    level, loggers = plans.level, [logging.getLogger(), logging.getLogger("uvicorn")]
    plans.setLevel(logging.INFO)
    for logger in loggers:
        logger.addHandler(handler)
    try:
        yield handler
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
        plans.setLevel(level)


@pytest.fixture(scope="module")
def pair(tiny):
    """A real uvicorn server with gRPC beside it: (HTTP host:port, gRPC host:port); batches as they come."""
    with serve_both(tiny, models=["wote"]) as both:
        yield both


def count(http: str, status: str) -> float:
    """`plans_request_total{model="wote", status=...}` from the server's own /metrics."""
    for family in text_string_to_metric_families(httpx.get(f"http://{http}/metrics", timeout=10).text):
        for sample in family.samples:
            if sample.name == "plans_request_total" and sample.labels == {"model": "wote", "status": status}:
                return sample.value
    return 0.0


def reaches(http: str, status: str, want: float, within_s: float = 10.0) -> float:
    """The counter once it reaches `want` (or the deadline passes), then 0.3 s later: it must not go past."""
    deadline = time.monotonic() + within_s
    while count(http, status) < want and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    return count(http, status)


def body(seed: int) -> tuple[dict[str, np.ndarray], bytes]:
    """A good wote request (batch 1): its arrays and its msgpack body."""
    arrays = make_inputs(TINY["wote"], batch=1, seed=seed)
    return arrays, msgpack_body(arrays)


def test_a_client_gone_mid_upload_is_one_499_and_one_line(pair, logs, capfd):
    http, _ = pair
    before, answered = count(http, "499"), count(http, "200")
    _, data = body(1)
    upload = Upload(urlsplit(f"http://{http}").port, data)
    upload.send(len(upload.head) + 1000)  # headers and 1000 of the body's bytes, then the client is gone
    time.sleep(0.3)
    upload.sock.close()
    assert reaches(http, "499", before + 1) == before + 1
    assert count(http, "200") == answered
    (line,) = logs.gone()
    match = GONE.match(line)
    assert match, line
    assert 0 <= int(match[1]) <= 1000  # what the server had read of the 1000 sent when it saw the close
    assert match[2] == f"before its body was complete ({match[1]} of the {len(data)} declared)"
    assert logs.problems() == [] and "Traceback" not in capfd.readouterr().err


def test_a_client_gone_while_its_batch_runs_is_one_499_and_the_server_keeps_serving(
    pair, tiny, logs, capfd, monkeypatch
):
    http, _ = pair
    before = count(http, "499")
    _, data = body(2)
    with held_engine(monkeypatch) as (entered, release):
        upload = Upload(urlsplit(f"http://{http}").port, data)
        upload.send()  # the whole body: the request is decoded and its batch enters the engine
        assert entered.wait(10)
        upload.sock.close()
        assert reaches(http, "499", before + 1) == before + 1  # counted while the batch still runs
        release.set()
    (line,) = logs.gone()
    assert (
        line == f"wote: client went away after {len(data)} bytes, after its whole body, before the answer; nothing sent"
    )
    arrays, data = body(3)
    answer = httpx.post(f"http://{http}/v1/models/wote/predict", content=data, headers=MSG, timeout=30)
    engines = {g: Engine(tiny.model_dir / "wote" / f"{g}.onnx", warmup=False) for g in ("style", "learned")}
    want = direct(engines, arrays, "learned", 1.0)["fused_scores"]
    np.testing.assert_allclose(outputs_of(answer)["fused_scores"], want, atol=1e-5)
    assert count(http, "499") == before + 1
    assert logs.problems() == [] and "Traceback" not in capfd.readouterr().err


def test_a_cancelled_grpc_call_and_one_past_its_deadline_are_each_one_499(pair, logs, capfd, monkeypatch):
    http, addr = pair
    before = count(http, "499")
    arrays, _ = body(4)
    client = tg.InferenceServerClient(addr)
    with held_engine(monkeypatch) as (entered, release):
        done = threading.Event()
        call = client.async_infer("wote", tensors(tg, arrays), callback=lambda result, error: done.set())
        assert entered.wait(10)
        call.cancel()
        assert done.wait(5) and reaches(http, "499", before + 1) == before + 1
        code, _ = grpc_failure(lambda: client.infer("wote", tensors(tg, arrays), client_timeout=0.5))
        assert code == "DEADLINE_EXCEEDED"
        assert reaches(http, "499", before + 2) == before + 2
        release.set()
    whys = [GONE.match(line)[2] for line in logs.gone()]  # type: ignore[index]
    assert whys == ["it cancelled the call", "its deadline passed"]
    assert client.infer("wote", tensors(tg, arrays), client_timeout=30).as_numpy("fused_scores").shape == (1, 16)
    assert logs.problems() == [] and "Traceback" not in capfd.readouterr().err


@pytest.fixture(scope="module")
def shm_url(tiny):
    """Shared memory on, and every body decoded in a worker thread (PLANS_DECODE_OFFLOAD_BYTES=0)."""
    with serve(make_settings(tiny, models=["wote"], shared_memory=True, decode_offload_bytes=0)) as url:
        yield url


def test_a_client_gone_while_its_body_decodes_in_a_thread_leaves_no_region_leased(shm_url, logs, capfd, monkeypatch):
    """The request lets its regions go when its client leaves; the decode thread, still running, must not lease
    them again (else they could never be unregistered)."""
    http = shm_url.removeprefix("http://")
    arrays, _ = body(5)
    memory = shared_memory.SharedMemory(unique("dec"), create=True, size=sum(a.nbytes for a in arrays.values()))
    entered, go, real = threading.Event(), threading.Event(), v2_routes.from_v2

    def parse_when_told(*args):
        entered.set()
        go.wait(10)
        return real(*args)

    try:
        refs = put(memory, arrays)
        region = {"key": "/" + memory.name, "byte_size": memory.size}
        assert httpx.post(f"{shm_url}{REGISTER.format('dec')}", json=region).status_code == 200
        specs = [
            {
                "name": name,
                "datatype": V2_TYPES[arr.dtype.name],
                "shape": list(arr.shape),
                "parameters": {
                    "shared_memory_region": "dec",
                    "shared_memory_offset": refs[name]["offset"],
                    "shared_memory_byte_size": arr.nbytes,
                },
            }
            for name, arr in arrays.items()
        ]
        monkeypatch.setattr(v2_routes, "from_v2", parse_when_told)
        before = count(http, "499")
        upload = Upload(urlsplit(shm_url).port, json.dumps({"inputs": specs}).encode(), "/v2/models/wote/infer")
        upload.send()
        assert entered.wait(10)
        upload.sock.close()
        assert reaches(http, "499", before + 1) == before + 1  # the request is over while its body still decodes
        go.set()
        freed = [httpx.post(f"{shm_url}/v2/systemsharedmemory/region/dec/unregister").status_code]
        deadline = time.monotonic() + 5
        while freed[-1] != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
            freed.append(httpx.post(f"{shm_url}/v2/systemsharedmemory/region/dec/unregister").status_code)
        assert freed[-1] == 200, freed
    finally:
        go.set()
        memory.close()
        memory.unlink()
    assert len(logs.gone()) == 1 and logs.problems() == [] and "Traceback" not in capfd.readouterr().err


def test_a_client_gone_mid_body_on_a_shm_route_is_one_line_without_a_traceback(shm_url, logs, capfd):
    """The FastAPI routes (here register) read their body through deps.read_body: a client that leaves is one line."""
    region = json.dumps({"key": "/plans_never_sent", "byte_size": 64}).encode()
    upload = Upload(urlsplit(shm_url).port, region, REGISTER.format("gone"))
    upload.send(len(upload.head) + 10)  # ten bytes of the JSON body, then the client is gone
    time.sleep(0.3)
    upload.sock.close()
    deadline = time.monotonic() + 5
    while not [r for r in logs.records if "went away" in r.getMessage()] and time.monotonic() < deadline:
        time.sleep(0.05)
    (line,) = [r.getMessage() for r in logs.records if "went away" in r.getMessage()]
    assert line.startswith(f"{REGISTER.format('gone')}: client went away after ") and "before its body" in line
    assert httpx.get(f"{shm_url}/v2/health/ready").status_code == 200
    assert logs.problems() == [] and "Traceback" not in capfd.readouterr().err
