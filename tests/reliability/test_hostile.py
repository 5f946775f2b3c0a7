"""The hostile-input table (issue 14): bodies built to stall or balloon the decoder, uploads that stall, budgets.

Each row is answered with its 4xx (or 503/408) while a probe hits `/v2/health/live` every 10 ms against a
real `plans-serve` on 127.0.0.1; the server's peak RSS comes from the kernel (`VmHWM` after resetting it
through `/proc/PID/clear_refs`), not from sampling. The admission middleware is also driven directly over
ASGI, where "nothing was read" can be checked exactly.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench import server as bench_server
from service import codec
from service.admission import Admission, Budget
from service.app import create_app
from tests.helpers.tiny import TINY, make_inputs, make_settings
from tests.helpers.wire import msgpack_body, v2, v2_good

MIB = 1 << 20
BODY_TIMEOUT_S = 2.0
MAX_BODY = 64 * MIB
BUDGET = 256 * MIB
PROBE_LIMIT_S = 0.1  # no health probe waits longer than this while a hostile request is handled
ENV = {
    "PLANS_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S),
    "PLANS_MAX_BODY_BYTES": str(MAX_BODY),
    "PLANS_THREADS": "1",
    "PLANS_MAX_INFLIGHT_BYTES": str(BUDGET),
    "PLANS_MAX_CONNECTIONS": "512",
    "PLANS_GRPC_PORT": "0",
}
PREDICT = "/v1/models/wote/predict"
MSGPACK_TYPE = {"Content-Type": codec.MSGPACK}


@pytest.fixture(scope="module")
def srv(tiny, tmp_path_factory):
    """One `plans-serve` process (`--workers 1`: the budgets are per process, and its RSS is the one measured)."""
    log = Path(tmp_path_factory.mktemp("hostile")) / "serve.log"
    port = bench_server.free_port()
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "--host",
        bench_server.HOST,
        "--port",
        str(port),
        "--workers",
        "1",
        "--log-level",
        "warning",
    ]
    env = {**bench_server.SERVICE_DEFAULTS, "PLANS_MODEL_DIR": str(tiny.model_dir), "PLANS_MODELS": "wote", **ENV}
    with bench_server.Server(cmd, port, "/v2/health/ready", log, env) as server:
        yield server


def get_live(url: str) -> int:
    """GET /v2/health/live on a fresh connection, as a kubelet's probe does; its status code (0: no answer)."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=5) as sock:
        sock.sendall(f"GET /v2/health/live HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        answer = read_until_closed(sock, time.monotonic() + 5)
    return int(answer.split(b" ", 2)[1]) if answer.startswith(b"HTTP/1.1 ") else 0


class Probe:
    """A thread that GETs /v2/health/live every 10 ms and keeps the worst wait (a fresh connection each time)."""

    def __init__(self, url: str) -> None:
        self.url, self.waits, self.failures = url, [], []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            start = time.perf_counter()
            try:
                status = get_live(self.url)
            except (OSError, AssertionError) as exc:
                status = repr(exc)
            self.waits.append(time.perf_counter() - start)
            if status != 200:
                self.failures.append(status)
            self._stop.wait(0.01)

    def __enter__(self) -> Probe:
        self._thread.start()
        time.sleep(0.1)  # some probes before the hostile request, to see the server's usual answer time
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.1)
        self._stop.set()
        self._thread.join(timeout=10)

    def check(self) -> None:
        assert len(self.waits) >= 10 and not self.failures, (len(self.waits), self.failures[:3])
        assert max(self.waits) < PROBE_LIMIT_S, f"a health probe waited {max(self.waits) * 1e3:.0f} ms"


def reset_peak_rss(pid: int) -> int:
    """Reset the kernel's peak-RSS mark of `pid` to its current RSS (clear_refs 5); return that RSS in bytes."""
    Path(f"/proc/{pid}/clear_refs").write_text("5")
    return status_kib(pid, "VmRSS") << 10


def peak_rss(pid: int) -> int:
    return status_kib(pid, "VmHWM") << 10


def status_kib(pid: int, key: str) -> int:
    line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith(key + ":"))
    return int(line.split()[1])


def msgpack_bomb(size: int) -> bytes:
    """`size` bytes of msgpack: an array32 that claims size-5 items, each an empty map (one byte each)."""
    return b"\xdd" + struct.pack(">I", size - 5) + b"\x80" * (size - 5)


def json_bomb(kind: str, size: int) -> bytes:
    """`size`-ish bytes of JSON built to cost many times their size as Python objects."""
    if kind == "zeros-as-bev":  # a flat list of numbers where a (B, C, H, W) tensor goes
        n = size // 2
        return b'{"inputs": {"bev": [' + b"0," * (n - 1) + b"0]}}"
    unit = {"empty-lists": b"[],", "empty-maps": b"{},", "one-item-lists": b"[0],"}[kind]
    return b'{"inputs": {"bev": [' + unit * (size // len(unit)) + b"[]]}}"


UPLOADER = """
import socket, sys
host, port, path, ctype, file = sys.argv[1:]
body = open(file, "rb").read()
with socket.create_connection((host, int(port)), timeout=60) as s:
    s.sendall(f"POST {path} HTTP/1.1\\r\\nHost: {host}\\r\\nContent-Type: {ctype}\\r\\n"
              f"Content-Length: {len(body)}\\r\\nConnection: close\\r\\n\\r\\n".encode())
    s.sendall(body)
    answer = b"".join(iter(lambda: s.recv(65536), b""))
sys.stdout.buffer.write(answer)
"""


def post_hostile(srv, body: bytes, content_type: str, tmp_path: Path) -> tuple[int, dict, int, int]:
    """POST `body` from another process (the probe's timings see the server, not this process's GIL) while
    probing; the status, the JSON answer, and the server's peak RSS growth over its RSS before."""
    file = tmp_path / "body"
    file.write_bytes(body)
    host, port = srv.url.removeprefix("http://").split(":")
    before = reset_peak_rss(srv.proc.pid)
    with Probe(srv.url) as probe:
        out = subprocess.run(
            [sys.executable, "-c", UPLOADER, host, port, PREDICT, content_type, str(file)],
            capture_output=True,
            timeout=60,
            check=True,
        ).stdout
    probe.check()
    head, _, answer = out.partition(b"\r\n\r\n")
    return int(head.split(b" ", 2)[1]), json.loads(answer), peak_rss(srv.proc.pid) - before, len(body)


# -- decoding that cannot stall or balloon --------------------------------------------------------------
@pytest.mark.parametrize("size", [8 * MIB, MAX_BODY], ids=["8MB", "64MiB"])
def test_msgpack_bomb_is_a_4xx_without_stalling_probes_or_ballooning(srv, size, tmp_path):
    status, answer, growth, n = post_hostile(srv, msgpack_bomb(size), codec.MSGPACK, tmp_path)
    assert status == 400 and answer["error"].startswith("body:"), answer
    assert growth <= 2 * n, f"peak RSS grew {growth / MIB:.0f} MiB for a {n / MIB:.0f} MiB body"


@pytest.mark.parametrize(
    "kind,size",
    [
        ("zeros-as-bev", 8 * MIB),
        ("zeros-as-bev", MAX_BODY),
        ("empty-lists", MAX_BODY),
        ("empty-maps", 8 * MIB),
        ("one-item-lists", MAX_BODY),
    ],
)
def test_json_bomb_is_a_4xx_without_stalling_probes_or_ballooning(srv, kind, size, tmp_path):
    status, answer, growth, n = post_hostile(srv, json_bomb(kind, size - 64), codec.JSON, tmp_path)
    assert status in (400, 413) and answer["error"].startswith("body:"), answer
    assert growth <= 2 * n, f"peak RSS grew {growth / MIB:.0f} MiB for a {n / MIB:.0f} MiB body"


def test_deeply_nested_json_lists_are_a_400_from_the_depth_bound(srv, tmp_path):
    body = b'{"inputs": {"bev": ' + b"[" * 200_000 + b"0" + b"]" * 200_000 + b"}}"
    status, answer, _, _ = post_hostile(srv, body, codec.JSON, tmp_path)
    assert status == 400 and answer["error"].startswith("body:"), answer


def test_nested_list_within_the_bounds_still_decodes_exactly(srv, tiny):
    """The bounds refuse bombs, not valid list bodies: a B=2 request of nested lists matches its msgpack twin."""
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=41)
    as_msgpack = httpx.post(srv.url + PREDICT, content=msgpack_body(inputs), headers=MSGPACK_TYPE)
    as_lists = httpx.post(srv.url + PREDICT, json={"inputs": {n: a.tolist() for n, a in inputs.items()}})
    want = codec.decode_outputs(msgpack.unpackb(as_msgpack.content)["outputs"])["fused_scores"]
    got = codec.decode_outputs(as_lists.json()["outputs"])["fused_scores"]
    np.testing.assert_array_equal(got, want)  # float64 lists of float32 values cast back exactly


# -- admission over the wire ------------------------------------------------------------------------------
def stalled_upload(url: str, length: int, sent: bytes = b"\x82") -> socket.socket:
    """A connection that sends its headers declaring `length` body bytes, then `sent`, then nothing."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=30)
    head = (
        f"POST {PREDICT} HTTP/1.1\r\nHost: {host}\r\nContent-Type: {codec.MSGPACK}\r\nContent-Length: {length}\r\n\r\n"
    )
    sock.sendall(head.encode() + sent)
    return sock


def read_until_closed(sock: socket.socket, deadline: float) -> bytes:
    """Everything the server sends on `sock` until it closes the connection (or the deadline passes)."""
    chunks = []
    while time.monotonic() < deadline:
        sock.settimeout(max(deadline - time.monotonic(), 0.01))
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        except ConnectionResetError:
            chunk = b""
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)
    raise AssertionError(f"still open at the deadline; got {b''.join(chunks)[:80]!r}")


def test_stalled_uploads_get_408_and_are_closed_while_health_answers(srv):
    start = time.monotonic()
    with Probe(srv.url) as probe:
        socks = [stalled_upload(srv.url, MIB) for _ in range(200)]
        deadline = start + BODY_TIMEOUT_S + 5
        answers = [read_until_closed(s, deadline) for s in socks]
    for s in socks:
        s.close()
    probe.check()
    assert all(a.startswith(b"HTTP/1.1 408 ") and b"PLANS_BODY_TIMEOUT_S" in a for a in answers), answers[0][:200]
    assert time.monotonic() - start >= BODY_TIMEOUT_S - 0.5  # the deadline is the setting, not something sooner


def test_connection_with_partial_headers_is_closed_at_the_deadline(srv):
    host, port = srv.url.removeprefix("http://").split(":")
    start = time.monotonic()
    socks = [socket.create_connection((host, int(port)), timeout=30) for _ in range(20)]
    for s in socks:
        s.sendall(f"POST {PREDICT} HTTP/1.1\r\nHost: {host}\r\nContent-Len".encode())
    answers = [read_until_closed(s, start + BODY_TIMEOUT_S + 5) for s in socks]
    for s in socks:
        s.close()
    assert answers == [b""] * 20  # closed without an answer: there was no request to answer
    assert time.monotonic() - start >= BODY_TIMEOUT_S - 0.5


def test_bytes_in_flight_budget_refuses_with_503_before_reading_the_body(srv, tiny):
    held = [stalled_upload(srv.url, 60 * MIB) for _ in range(BUDGET // (60 * MIB))]  # 4 x 60 MiB of 256 MiB
    time.sleep(0.2)  # admitted: each holds its declared bytes
    refused = stalled_upload(srv.url, 60 * MIB, sent=b"")
    answer = read_until_closed(refused, time.monotonic() + 5)
    refused.close()
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 503 ") and b"retry-after: 1" in head.lower(), head
    assert b"PLANS_MAX_INFLIGHT_BYTES" in body
    for s in held:
        s.close()  # the server sees the disconnects and gives their bytes back
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=42)
    deadline, status = time.monotonic() + 5, None
    while status != 200 and time.monotonic() < deadline:
        status = httpx.post(srv.url + PREDICT, content=msgpack_body(inputs), headers=MSGPACK_TYPE).status_code
        time.sleep(0.05)
    assert status == 200


def test_body_over_the_limit_names_the_setting_the_size_and_float16(srv):
    """Issue 17: resworld at B=2 (float32 bev) needs 81933005 bytes; the 413 says how to get there."""
    sock = stalled_upload(srv.url, 81_933_005, sent=b"")
    sock.settimeout(10)
    answer = b""
    while b"\r\n\r\n" not in answer or not answer.endswith(b"}"):  # the head and the JSON body may come apart
        chunk = sock.recv(65536)
        assert chunk, answer
        answer += chunk
    sock.close()
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413 "), head
    message = json.loads(body)["error"]
    assert all(t in message for t in ("PLANS_MAX_BODY_BYTES", "81933005", str(MAX_BODY), "float16")), message


# -- admission, driven over ASGI ---------------------------------------------------------------------------
class App:
    """A stand-in app that reads the whole body (recording each chunk) unless told to wait on an event first."""

    def __init__(self) -> None:
        self.calls, self.chunks, self.gate = 0, [], asyncio.Event()

    async def __call__(self, scope, receive, send) -> None:
        self.calls += 1
        if scope["path"] == "/hold":
            await self.gate.wait()
        more = True
        while more:
            message = await receive()
            self.chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})


def http_scope(path: str = PREDICT, length: int | None = None) -> dict:
    headers = [] if length is None else [(b"content-length", str(length).encode())]
    return {"type": "http", "path": path, "method": "POST", "headers": headers}


class Client:
    """One ASGI request: its body chunks (or a stall), what was sent back, and how many chunks were pulled."""

    def __init__(self, chunks: list[bytes], stall: bool = False) -> None:
        self.chunks, self.stall, self.pulled, self.sent = list(chunks), stall, 0, []

    async def receive(self) -> dict:
        if not self.chunks:
            if self.stall:
                await asyncio.Event().wait()  # never set: the client sends nothing more
            return {"type": "http.disconnect"}
        self.pulled += 1
        chunk = self.chunks.pop(0)
        return {"type": "http.request", "body": chunk, "more_body": bool(self.chunks) or self.stall}

    async def send(self, message: dict) -> None:
        self.sent.append(message)

    @property
    def status(self) -> int:
        return self.sent[0]["status"]

    def header(self, name: bytes) -> bytes | None:
        return dict(self.sent[0]["headers"]).get(name)


def admission(app, max_requests: int = 4, max_bytes: int = 1000, timeout_s: float = 5.0, full: tuple = ()) -> Admission:
    return Admission(
        app,
        budget=Budget(max_requests, max_bytes),
        body_timeout_s=timeout_s,
        max_body_bytes=800,
        queue_full=lambda model: model in full,
    )


def test_asgi_over_the_byte_budget_is_503_with_nothing_read():
    async def main():
        app = App()
        mw = admission(app)
        first = Client([b"x" * 600])
        hold = asyncio.create_task(mw(http_scope("/hold", 600), first.receive, first.send))
        await asyncio.sleep(0)
        second = Client([b"y" * 500])
        await mw(http_scope(length=500), second.receive, second.send)  # 600 + 500 > 1000
        assert second.status == 503 and second.header(b"retry-after") == b"1"
        assert second.header(b"connection") == b"close"
        assert second.pulled == 0 and app.calls == 1  # refused from the headers: no chunk read, no app
        app.gate.set()
        await hold
        third = Client([b"z" * 500])
        await mw(http_scope(length=500), third.receive, third.send)  # the first one's bytes were given back
        assert third.status == 200 and mw.budget.bytes == 0 and mw.budget.requests == 0

    asyncio.run(main())


def test_asgi_chunked_body_is_counted_as_it_arrives():
    async def main():
        mw = admission(App())
        client = Client([b"a" * 400, b"b" * 400, b"c" * 400])  # no Content-Length: 1200 > 1000 on the third chunk
        await mw(http_scope(), client.receive, client.send)
        assert client.status == 503 and client.pulled == 3 and b"PLANS_MAX_INFLIGHT_BYTES" in client.sent[1]["body"]
        assert mw.budget.bytes == 0

    asyncio.run(main())


def test_asgi_request_limit_and_full_queue_are_503_and_probes_always_pass():
    async def main():
        app = App()
        mw = admission(app, max_requests=1, full=("resworld",))
        held = Client([b"x"])
        hold = asyncio.create_task(mw(http_scope("/hold", 1), held.receive, held.send))
        await asyncio.sleep(0)
        over, probe = Client([b""]), Client([b""])
        await mw(http_scope(length=0), over.receive, over.send)
        await mw(http_scope("/v2/health/ready", 0), probe.receive, probe.send)
        assert over.status == 503 and b"PLANS_MAX_CONNECTIONS" in over.sent[1]["body"] and probe.status == 200
        app.gate.set()
        await hold
        queued = Client([b"x"])
        await mw(http_scope("/v2/models/resworld/infer", 1), queued.receive, queued.send)
        assert queued.status == 503 and b"PLANS_QUEUE_LIMIT" in queued.sent[1]["body"] and queued.pulled == 0

    asyncio.run(main())


def test_asgi_stalled_chunk_is_408_with_connection_close():
    async def main():
        mw = admission(App(), timeout_s=0.05)
        client = Client([b"x" * 10], stall=True)
        start = time.perf_counter()
        await mw(http_scope(length=100), client.receive, client.send)
        waited = time.perf_counter() - start
        assert client.status == 408 and client.header(b"connection") == b"close" and 0.05 <= waited < 1.0
        assert mw.budget.bytes == 0 and mw.budget.requests == 0

    asyncio.run(main())


# -- V2 JSON as strict as v1; V2 parameters ----------------------------------------------------------------
V2_STRICT = [  # id, input name, its first value replaced by, status, text
    ("uint8-fraction", "semantic", 1.7, 422, "inputs.semantic.data"),
    ("uint8-out-of-range", "semantic", 300, 422, "inputs.semantic.data"),
    ("uint8-negative", "semantic", -1, 422, "inputs.semantic.data"),
    ("uint8-bool", "semantic", True, 422, "inputs.semantic.data"),
    ("fp32-number-as-string", "ego", "1e3", 422, "inputs.ego.data"),
    ("fp32-bool", "ego", True, 422, "inputs.ego.data"),
    ("fp32-null", "ego", None, 422, "inputs.ego.data"),
]


def strict_case(name: str, first: object) -> list[dict]:
    """The good V2 request with the first value of input `name` replaced by `first`."""
    specs = v2_good()
    for spec in specs:
        if spec["name"] == name:
            spec["data"] = [first] + spec["data"][1:]
    return specs


@pytest.mark.parametrize("name,first,status,text", [c[1:] for c in V2_STRICT], ids=[c[0] for c in V2_STRICT])
def test_v2_json_data_is_checked_as_strictly_as_v1(client, name, first, status, text):
    body, headers = v2(strict_case(name, first), parameters={"cost_source": "rule"})
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == status and text in r.json()["error"], r.text[:300]


def test_v1_nested_list_with_a_bool_is_refused_like_v2(client):
    inputs = {n: a.tolist() for n, a in make_inputs(TINY["wote"], batch=1).items()}
    inputs["ego"][0][0] = True  # numpy alone would make it 1.0
    r = client.post(PREDICT, json={"inputs": inputs})
    assert r.status_code == 422 and "inputs.ego" in r.json()["error"], r.text[:300]


V2_PARAMETERS = [  # id, request parameters, status, text
    ("unknown", {"lamda": 1.0}, 400, "parameters.lamda"),
    ("triton-prefixed-unknown", {"triton_anything": 1}, 400, "parameters.triton_anything"),
    ("sequence", {"sequence_id": 7, "sequence_start": True, "sequence_end": False}, 400, "parameters.sequence_id"),
    ("timeout-negative", {"timeout": -1}, 400, "parameters.timeout"),
    ("timeout-not-an-integer", {"timeout": "soon"}, 400, "parameters.timeout"),
    ("priority-not-an-integer", {"priority": 1.5}, 400, "parameters.priority"),
]


@pytest.mark.parametrize("parameters,status,text", [c[1:] for c in V2_PARAMETERS], ids=[c[0] for c in V2_PARAMETERS])
def test_v2_request_parameters_beyond_ours_and_tritons_are_refused(client, parameters, status, text):
    body, headers = v2(v2_good(), parameters=parameters)
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == status and text in r.json()["error"], r.text[:300]


def test_v2_standard_parameters_that_tritonclient_sends_are_accepted(client):
    body, headers = v2(v2_good(), parameters={"priority": 3, "timeout": 5_000_000, "binary_data_output": False})
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == 200, r.text[:300]


def test_v2_timeout_is_the_requests_own_deadline(tiny):
    """With a 300 ms batching window, timeout=50 ms (in microseconds, as Triton's) is a 504; no timeout waits."""
    with TestClient(create_app(make_settings(tiny, models=["wote"], max_queue_delay_ms=300.0))) as c:
        body, headers = v2(v2_good(), parameters={"timeout": 50_000})
        start = time.perf_counter()
        r = c.post("/v2/models/wote/infer", content=body, headers=headers)
        waited = time.perf_counter() - start
        assert r.status_code == 504 and "timeout" in r.json()["error"], r.text[:300]
        assert waited < 0.3  # answered at its own deadline, not the window's end or request_timeout_s
        body, headers = v2(v2_good())
        assert c.post("/v2/models/wote/infer", content=body, headers=headers).status_code == 200
