"""The hostile-input table (issue 14): bodies built to stall or balloon the decoder, uploads that stall, budgets.

Each row is answered with its 4xx (or 503/408) while a probe hits `/v2/health/live` every 10 ms against a
real `plans-serve` on 127.0.0.1 (each probe answered 200), and the server's event loop, watched from inside
(LAG_WATCHER), stalls no more than for a plain request of the same size, or for idling, measured in the same
test (a probe's own wait is no measure on a busy machine: it waits for this process and the scheduler too);
the server's peak RSS comes from the kernel (`VmHWM` after resetting it through `/proc/PID/clear_refs`), not
from sampling. The admission middleware driven directly over ASGI, where
"nothing was read" can be checked exactly: test_hostile_asgi.py; V2 strictness: test_hostile_v2.py.
"""

from __future__ import annotations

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

from bench import server as bench_server
from service import codec
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body

MIB = 1 << 20
BODY_TIMEOUT_S = 2.0
MAX_BODY = 64 * MIB
BUDGET = 256 * MIB
# the loop may stall up to 2x its stall for the baseline + this: 5x the worst idle stall per second measured with
# two busy loops beside (load 8: 6-9 ms), where an unbounded decode stalls it for 0.2 s to seconds
LAG_SLACK_S = 0.05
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
LAG_PERIOD_S = 0.002
# plans-serve with a watcher on its event loop: a task sleeps LAG_PERIOD_S at a time and appends "start end" (its
# time.monotonic(), the clock this process reads too) to $PLANS_LAG_FILE when it woke more than 1 ms late: the
# loop's own view of each stall, with no client, socket or scheduler of this process in between.
LAG_WATCHER = f"""
import asyncio, os, time
import service.cli as cli

async def watch(path):
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    while True:
        start = time.monotonic()
        await asyncio.sleep({LAG_PERIOD_S})
        end = time.monotonic()
        if end - start > {LAG_PERIOD_S} + 0.001:
            os.write(fd, f"{{start}} {{end}}\\n".encode())

class Watched(cli.DrainingServer):
    async def startup(self, sockets=None):
        self.watcher = asyncio.get_running_loop().create_task(watch(os.environ["PLANS_LAG_FILE"]))
        await super().startup(sockets)

cli.DrainingServer = Watched
cli.main()
"""


@pytest.fixture(scope="module")
def srv(tiny, tmp_path_factory):
    """One `plans-serve` process (`--workers 1`: the budgets are per process, and its RSS and loop are the ones
    measured), its loop watched (LAG_WATCHER); `.lag_file` is where the watcher writes."""
    folder = Path(tmp_path_factory.mktemp("hostile"))
    env = ENV | {"PLANS_LAG_FILE": str(folder / "lag.txt")}
    server = bench_server.service(tiny.model_dir, ["wote"], folder / "serve.log", env, workers=1)
    assert server.cmd[1:3] == ["-m", "service.cli"]
    server.cmd[1:3] = ["-c", LAG_WATCHER]  # the same arguments, to the same main()
    server.lag_file = folder / "lag.txt"
    with server:
        yield server


class LoopLag:
    """The server loop's worst stall while the block runs, from the samples its watcher wrote (LAG_WATCHER)."""

    def __init__(self, srv) -> None:
        self.path, self.worst = srv.lag_file, 0.0

    def __enter__(self) -> LoopLag:
        self.start = time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.05)  # a stall that ends as the block ends is written when the watcher wakes
        end = time.monotonic()
        text = self.path.read_text() if self.path.exists() else ""
        for start, stop in (map(float, line.split()) for line in text.splitlines()):
            if stop >= self.start and start <= end:
                self.worst = max(self.worst, stop - start - LAG_PERIOD_S)

    def check(self, baseline: LoopLag) -> None:
        limit = 2 * baseline.worst + LAG_SLACK_S
        assert self.worst <= limit, (
            f"the server's loop stalled {self.worst * 1e3:.0f} ms, over {limit * 1e3:.0f} "
            f"(its baseline in this test: {baseline.worst * 1e3:.0f} ms)"
        )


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
        """Every probe answered 200 (how long each waited depends on this machine's load: LoopLag measures that)."""
        assert len(self.waits) >= 10 and not self.failures, (len(self.waits), self.failures[:3])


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


def plain_body(content_type: str, size: int) -> bytes:
    """About `size` bytes of `content_type` that decode at once (one bin or one string as bev) and are refused."""
    if content_type == codec.MSGPACK:
        return msgpack.packb({"inputs": {"bev": b"\0" * (size - 32)}})
    return b'{"inputs": {"bev": "' + b"0" * (size - 32) + b'"}}'


def upload(srv, body: bytes, content_type: str, tmp_path: Path) -> tuple[int, dict, LoopLag]:
    """POST `body` from another process (neither this process's GIL nor its memory is the server's) while
    probing; the status, the JSON answer and the server loop's worst stall meanwhile."""
    file = tmp_path / "body"
    file.write_bytes(body)
    host, port = srv.url.removeprefix("http://").split(":")
    with Probe(srv.url) as probe, LoopLag(srv) as lag:
        out = subprocess.run(
            [sys.executable, "-c", UPLOADER, host, port, PREDICT, content_type, str(file)],
            capture_output=True,
            timeout=60,
            check=True,
        ).stdout
    probe.check()
    head, _, answer = out.partition(b"\r\n\r\n")
    return int(head.split(b" ", 2)[1]), json.loads(answer), lag


def post_hostile(srv, body: bytes, content_type: str, tmp_path: Path) -> tuple[int, dict, int, int]:
    """POST `body`, after a plain body of the same size and type (the baseline of the loop's stall, which
    reading the body alone costs); the status, the JSON answer, and the server's peak RSS growth over its RSS
    before."""
    plain_status, _, baseline = upload(srv, plain_body(content_type, len(body)), content_type, tmp_path)
    assert plain_status == 400
    before = reset_peak_rss(srv.proc.pid)
    status, answer, lag = upload(srv, body, content_type, tmp_path)
    growth = peak_rss(srv.proc.pid) - before
    lag.check(baseline)
    return status, answer, growth, len(body)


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
    with Probe(srv.url), LoopLag(srv) as idle:
        time.sleep(1.0)  # the baseline: the loop answering probes only
    start = time.monotonic()
    with Probe(srv.url) as probe, LoopLag(srv) as lag:
        socks = [stalled_upload(srv.url, MIB) for _ in range(200)]
        deadline = start + BODY_TIMEOUT_S + 5
        answers = [read_until_closed(s, deadline) for s in socks]
    for s in socks:
        s.close()
    probe.check()
    lag.check(idle)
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
