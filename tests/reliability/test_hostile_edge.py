"""The edges of the hostile-input table (issue 22), over the wire: header floods, idle connections, slow readers.

One real `plans-serve` (one worker, a token set: none of these needs one) on 127.0.0.1 with short deadlines. A
separate process probes `/v2/health/ready` every 50 ms on fresh connections, as a kubelet does; its waits during
an attack are compared with its own waits before it, in the same test (this machine is shared: no fixed wall
bound). Peak RSS is the kernel's `VmHWM` of the server after resetting it (test_hostile.py's helpers).
"""

from __future__ import annotations

import json
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest

from bench import server as bench_server
from service import codec
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import TOKEN, msgpack_body
from tests.reliability.test_hostile import peak_rss, read_until_closed, reset_peak_rss, status_kib

MIB = 1 << 20
IDLE_S, HEADER_S, SEND_S = 3.0, 8.0, 12.0
MAX_OPEN = 400
MAX_BODY, BUDGET = 8 * MIB, 24 * MIB  # the budget: two of the large answers below waiting at once
BIG_BATCH = 900  # a tiny wote request whose JSON-list answer is about 18 MB (its body: about 5 MB)
ENV = {
    "PLANS_API_TOKEN": TOKEN,
    "PLANS_IDLE_TIMEOUT_S": str(IDLE_S),
    "PLANS_BODY_TIMEOUT_S": str(HEADER_S),
    "PLANS_SEND_TIMEOUT_S": str(SEND_S),
    "PLANS_MAX_OPEN_CONNECTIONS": str(MAX_OPEN),
    "PLANS_MAX_BODY_BYTES": str(MAX_BODY),
    "PLANS_MAX_INFLIGHT_BYTES": str(BUDGET),
    "PLANS_MAX_BATCH_SIZE": str(BIG_BATCH),
    "PLANS_MALLOC_MMAP_THRESHOLD": "131072",  # freed answers leave the process: RSS shows the release
    "PLANS_THREADS": "1",
    "PLANS_GRPC_PORT": "0",
}
PREDICT = "/v1/models/wote/predict"
HEADERS = {"Content-Type": codec.MSGPACK, "Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def srv(tiny, tmp_path_factory):
    log = Path(tmp_path_factory.mktemp("hostile_edge")) / "serve.log"
    with bench_server.service(tiny.model_dir, ["wote"], log, ENV, workers=1) as server:
        yield server


def address(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


# -- the probe: another process -------------------------------------------------------------------------------
PROBER = """
import json, socket, sys, threading, time
host, port = sys.argv[1], int(sys.argv[2])
stop, out = threading.Event(), []
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
while not stop.is_set():
    start = time.monotonic()
    try:
        with socket.create_connection((host, port), timeout=30) as s:
            s.sendall(f"GET /v2/health/ready HTTP/1.1\\r\\nHost: {host}\\r\\nConnection: close\\r\\n\\r\\n".encode())
            answer = b"".join(iter(lambda: s.recv(65536), b""))
        status = int(answer.split(b" ", 2)[1]) if answer.startswith(b"HTTP/1.1 ") else 0
    except OSError as exc:
        status = repr(exc)
    out.append((start, time.monotonic() - start, status))
    stop.wait(0.05)
print(json.dumps(out))
"""


class Probe:
    """`/v2/health/ready` every 50 ms from another process; `mark()` ends the baseline and starts the attack."""

    def __init__(self, url: str) -> None:
        self.url, self.attack_from = url, None

    def __enter__(self) -> Probe:
        host, port = address(self.url)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PROBER, host, str(port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        time.sleep(1.0)  # the baseline: about 20 probes before the attack
        return self

    def mark(self) -> None:
        self.attack_from = time.monotonic()

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.5)  # probes after the attack too: a stall it left behind shows
        out, _ = self.proc.communicate("", timeout=60)
        self.probes = json.loads(out)

    def check(self) -> None:
        """Every probe 200; the worst wait from the attack on at most 3x the baseline's worst, plus 0.25 s."""
        bad = [p for p in self.probes if p[2] != 200]
        assert not bad, bad[:3]
        before = [w for t, w, _ in self.probes if t < self.attack_from]
        after = [w for t, w, _ in self.probes if t >= self.attack_from]
        assert len(before) >= 5 and len(after) >= 5, (len(before), len(after))
        assert max(after) <= 3 * max(before) + 0.25, f"probes waited up to {max(after):.3f} s, {max(before):.3f} before"


# -- request lines and headers ----------------------------------------------------------------------------------
def flood(url: str, start: bytes, unit: bytes, total: int, end: bytes = b"\r\n\r\n") -> bytes:
    """Send `start`, then `unit` repeated up to `total` bytes, then `end`, until the server closes; its answer."""
    sock = socket.create_connection(address(url), timeout=30)
    try:
        sock.sendall(start)
        chunk = unit * max(1, (256 << 10) // len(unit))
        for _ in range(total // len(chunk)):
            sock.sendall(chunk)
        sock.sendall(end)
    except (BrokenPipeError, ConnectionResetError):
        pass  # closed by the server mid-flood: the answer came before the reset
    return read_until_closed(sock, time.monotonic() + 30)


def answer_of(raw: bytes) -> tuple[int, str]:
    head, _, body = raw.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 "), raw[:200]
    assert b"connection: close" in head.lower(), head
    return int(head.split(b" ", 2)[1]), json.loads(body)["error"]


GET = b"GET /v2/health/ready HTTP/1.1\r\nHost: plans\r\n"
FLOODS = {  # the rows: what is sent, and the answer it gets (no token: the caps are before any route)
    "64MB-of-headers": (GET, b"X-Flood: 1\r\n", 64 * MIB, b"\r\n", 431, "PLANS_MAX_HEADERS"),
    "16MB-header-value": (GET + b"X-Big: ", b"a" * 4096, 16 * MIB, b"\r\n\r\n", 431, "PLANS_MAX_HEADER_BYTES"),
    "16MB-url": (b"GET /", b"a" * 4096, 16 * MIB, b" HTTP/1.1\r\n\r\n", 414, "PLANS_MAX_URL_BYTES"),
    "64MB-inference-headers": (
        f"POST {PREDICT} HTTP/1.1\r\nHost: plans\r\nContent-Length: 10\r\n".encode(),
        b"X-" + b"b" * 1000 + b": 1\r\n",
        64 * MIB,
        b"\r\n",
        431,
        "PLANS_MAX_HEADER_BYTES",
    ),
}


@pytest.mark.parametrize("row", list(FLOODS))
def test_header_floods_are_refused_at_parse_time_without_memory_or_stalls(srv, row):
    start, unit, total, end, status, setting = FLOODS[row]
    before = reset_peak_rss(srv.proc.pid)
    with Probe(srv.url) as probe:
        probe.mark()
        raw = flood(srv.url, start, unit, total, end)
    probe.check()
    got, error = answer_of(raw)
    assert got == status and setting in error, (got, error)
    growth = peak_rss(srv.proc.pid) - before
    assert growth < 50 * MIB, f"peak RSS grew {growth / MIB:.0f} MiB"


QUERY = b"/v2/health/ready?"
CAPS = {  # one step past each cap, and the same request one step inside it (answered by its route)
    "101-headers": (  # with Host and Connection
        GET + b"".join(b"X-H%d: 1\r\n" % i for i in range(99)),
        GET + b"".join(b"X-H%d: 1\r\n" % i for i in range(98)),
        431,
        "headers: more than 100 (PLANS_MAX_HEADERS)",
    ),
    "8193-byte-value": (
        GET + b"X-Long: " + b"v" * 8193 + b"\r\n",
        GET + b"X-Long: " + b"v" * 8192 + b"\r\n",
        431,
        "headers.x-long: 8193 bytes, over 8192 (PLANS_MAX_HEADER_VALUE_BYTES)",
    ),
    "8193-byte-url": (
        b"GET " + QUERY + b"u" * (8193 - len(QUERY)) + b" HTTP/1.1\r\nHost: plans\r\n",
        b"GET " + QUERY + b"u" * (8192 - len(QUERY)) + b" HTTP/1.1\r\nHost: plans\r\n",
        414,
        "url: over 8192 bytes (PLANS_MAX_URL_BYTES)",
    ),
}


@pytest.mark.parametrize("row", list(CAPS))
def test_each_header_cap_names_its_setting_and_one_step_inside_it_is_served(srv, row):
    over, inside, status, text = CAPS[row]
    got, error = answer_of(exchange(srv.url, over + b"Connection: close\r\n\r\n"))
    assert got == status and error == text, (got, error)
    assert exchange(srv.url, inside + b"Connection: close\r\n\r\n").startswith(b"HTTP/1.1 200 ")


def exchange(url: str, data: bytes) -> bytes:
    with socket.create_connection(address(url), timeout=30) as sock:
        sock.sendall(data)
        return read_until_closed(sock, time.monotonic() + 30)


# -- idle connections -----------------------------------------------------------------------------------------
def closed(socks: list[socket.socket]) -> int:
    """How many of `socks` the server has closed (readable, and nothing to read)."""
    poll = select.poll()
    for s in socks:
        poll.register(s, select.POLLIN)
    by_fd = {s.fileno(): s for s in socks}
    count = 0
    for fd, _ in poll.poll(0):
        try:
            count += by_fd[fd].recv(1, socket.MSG_PEEK) == b""
        except ConnectionResetError:
            count += 1
    return count


def test_600_idle_connections_leave_probes_metrics_and_inference_answered(srv, tiny):
    with Probe(srv.url) as probe:
        probe.mark()
        idle = [socket.create_connection(address(srv.url), timeout=10) for _ in range(600)]
        try:
            inputs = make_inputs(tiny.configs["wote"], batch=1, seed=3)
            inference = httpx.post(srv.url + PREDICT, content=msgpack_body(inputs), headers=HEADERS, timeout=30)
            metrics = httpx.get(srv.url + "/metrics", timeout=30)
            evicted = closed(idle)  # before the idle deadline: the open-connection cap made room
        finally:
            for s in idle:
                s.close()
    probe.check()
    assert inference.status_code == 200 and "fused_scores" in msgpack.unpackb(inference.content)["outputs"]
    assert metrics.status_code == 200 and "plans_request_total" in metrics.text
    assert evicted >= 600 - MAX_OPEN, evicted


def test_a_connection_that_sends_nothing_is_closed_at_the_idle_deadline_before_the_header_one(srv):
    start = time.monotonic()
    silent = [socket.create_connection(address(srv.url), timeout=30) for _ in range(20)]
    partial = socket.create_connection(address(srv.url), timeout=30)
    partial.sendall(b"GET /v2/health/re")  # a request begun: the header deadline applies, not the idle one
    assert [read_until_closed(s, start + IDLE_S + 5) for s in silent] == [b""] * 20
    idle_closed = time.monotonic() - start
    assert idle_closed >= IDLE_S - 0.5
    assert closed([partial]) == 0  # still open past the idle deadline
    assert read_until_closed(partial, start + HEADER_S + 5) == b""
    assert time.monotonic() - start >= HEADER_S - 0.5
    for s in [*silent, partial]:
        s.close()


# -- slow readers ---------------------------------------------------------------------------------------------
def big_request(tiny) -> bytes:
    """A valid request whose answer is large: B = BIG_BATCH, float16 bev, outputs as JSON lists."""
    inputs = make_inputs(tiny.configs["wote"], batch=BIG_BATCH, seed=5)
    inputs["bev"] = inputs["bev"].astype(np.float16)
    body = msgpack_body(inputs, {"output_format": "list"})
    head = (
        f"POST {PREDICT} HTTP/1.1\r\nHost: plans\r\nContent-Type: {codec.MSGPACK}\r\nAccept: {codec.JSON}\r\n"
        f"Authorization: Bearer {TOKEN}\r\nContent-Length: {len(body)}\r\n\r\n"
    )
    return head.encode() + body


def never_reads(url: str, request: bytes) -> tuple[socket.socket, int]:
    """A client with a 4 KiB receive buffer that sends `request` and reads only the status line: (it, status)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(60)
    sock.connect(address(url))
    try:
        sock.sendall(request)
    except (BrokenPipeError, ConnectionResetError):
        pass  # refused from its headers and closed: the answer came before the reset
    line = b""
    while len(line) < 12:
        part = sock.recv(12 - len(line))
        assert part, "closed before a status line"
        line += part
    return sock, int(line[9:12])


def drain(sock: socket.socket) -> bytes:
    """What is left on `sock` until it closes."""
    sock.settimeout(10)
    chunks = []
    try:
        while chunk := sock.recv(1 << 20):
            chunks.append(chunk)
    except ConnectionResetError:
        pass
    return b"".join(chunks)


def rss(pid: int) -> int:
    return status_kib(pid, "VmRSS") << 10


def test_100_clients_that_never_read_large_answers_are_bounded_by_the_budget_and_dropped_at_the_deadline(srv, tiny):
    request = big_request(tiny)
    body = request.partition(b"\r\n\r\n")[2]
    whole = httpx.post(srv.url + PREDICT, content=body, headers=HEADERS | {"Accept": codec.JSON}, timeout=60)
    answer = len(whole.content)
    assert whole.status_code == 200 and answer > 16 * MIB  # the 18 MB answers
    kernel = int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2]) + (64 << 10)  # the most it takes
    held_at_least = answer - kernel  # what each answer not taken keeps in the process, and counts
    most = (BUDGET - len(body)) // held_at_least + 1  # answers the budget admits while the earlier ones wait
    base = rss(srv.proc.pid)
    ok, refused, start = [], [], time.monotonic()
    for _ in range(100):
        sock, status = never_reads(srv.url, request)
        (ok if status == 200 else refused).append((sock, status))
    loop_s = time.monotonic() - start
    assert loop_s < SEND_S - 3, f"the 100 clients took {loop_s:.1f} s: answers may have been dropped meanwhile"
    assert 1 <= len(ok) <= most, (len(ok), most)  # without the accounting every one of the 100 is admitted
    assert {s for _, s in refused} == {503} and b"PLANS_MAX_INFLIGHT_BYTES" in drain(refused[0][0])
    time.sleep(start + SEND_S - 2 - time.monotonic())
    held = rss(srv.proc.pid)
    assert held - base >= len(ok) * held_at_least // 2, (held - base) / MIB  # the answers are still in the process
    time.sleep(start + SEND_S + 3 - time.monotonic())
    freed = held - rss(srv.proc.pid)
    assert freed >= 0.8 * len(ok) * held_at_least, freed / MIB  # ...until the send deadline drops them
    got = [len(drain(s)) for s, _ in ok]
    assert all(g < answer for g in got), (got, answer)  # each was cut: only what the kernel held arrived
    for s, _ in ok + refused:
        s.close()
    after = httpx.post(srv.url + PREDICT, content=body, headers=HEADERS, timeout=60)
    assert after.status_code == 200  # the budget was given back
