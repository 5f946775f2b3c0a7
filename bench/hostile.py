"""Hostile requests mixed into a soak's valid traffic (issue 14), each checked against the answer it must get.

`Mix` runs an asyncio loop in a thread of the bench process. Every `tick_s` it reads how many valid requests the
server has answered with 200 (its own `plans_request_total` counter on `/metrics`: the hostile ones all get a 4xx)
and sends enough hostile requests, round-robin over the kinds, to keep them at `share` of all requests in the
current slice. Every request is raw HTTP/1.1 on its own connection (`Connection: close`), so that a body can lie
about its length or stop half-way. The bodies are built here, small and explicit, not imported from the tests:
the bench is shipped, the tests are not.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from bench import report, wire
from service import codec
from service.settings import Settings
from service.shm_region import SHM_DIR

TRUE = ("1", "true", "t", "yes", "y", "on")  # what pydantic reads as true for PLANS_SHARED_MEMORY
JSON_ITEMS = codec.JSON_MAX_ITEMS + 1  # one value over what the service parses: refused from the bytes (413)
DEPTH = 200_000  # far past the JSON parser's recursion limit
STALL_BYTES = 64 << 10  # what a stalled upload sends of its body before it stops
ASSET = "/docs/assets/swagger-ui-bundle.js"  # 1.5 MB answered from memory without a token: a cheap large answer
PIPELINED = 8  # copies of it a slow reader asks for at once: more than loopback's socket buffers hold (~3 MB)
Exchange = Callable[[str, int, bytes, float], Awaitable[tuple[int, bytes, float]]]


@dataclass(frozen=True)
class Kind:
    """One hostile request: the bytes sent on a fresh connection, and the answer it must get."""

    name: str
    what: str  # one line for the table
    data: bytes  # request line, headers, and as much body as is ever sent
    status: int
    text: str  # the error message must contain it (it names the field or the setting)
    within_s: tuple[float, float] | None = None  # the answer must come this long after the connection opened
    exchange: Exchange | None = None  # how it is sent and read, when not `exchange` (send, read until closed)


@dataclass(frozen=True)
class Record:
    """One hostile request's outcome; `bad` says what was wrong with its answer (None: as expected)."""

    slice: int  # -1: the warm-up
    kind: str
    status: int
    ms: float
    bad: str | None


def setting(env: dict[str, str], name: str) -> str:
    """A service setting as the server under test sees it: `env`'s value, else the service's default."""
    return env.get(f"PLANS_{name.upper()}", str(Settings.model_fields[name].default))


def head(method: str, path: str, content_type: str, length: int, extra: str = "") -> bytes:
    return (
        f"{method} {path} HTTP/1.1\r\nHost: plans\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {length}\r\nConnection: close\r\n{extra}\r\n"
    ).encode()


def post(path: str, content_type: str, body: bytes) -> bytes:
    return head("POST", path, content_type, len(body)) + body


# -- the bodies ---------------------------------------------------------------------------------------------------
def msgpack_bomb(size: int) -> bytes:
    """`size` bytes: a msgpack array32 that claims size - 5 items, each an empty map (one byte, 0x80, apiece)."""
    return b"\xdd" + struct.pack(">I", size - 5) + b"\x80" * (size - 5)


def json_flat_bomb(items: int) -> bytes:
    """`items` zeros in one flat JSON list where bev goes: two bytes each, and 32 as Python objects."""
    return b'{"inputs": {"bev": [' + b"0," * (items - 1) + b"0]}}"


def json_deep(depth: int) -> bytes:
    """A JSON list nested `depth` levels deep, one zero at the bottom."""
    return b'{"inputs": {"bev": ' + b"[" * depth + b"0" + b"]" * depth + b"}}"


def v1_msgpack(inputs: dict[str, np.ndarray], parameters: dict) -> bytes:
    """A v1 msgpack request of exactly these arrays (whatever their dtype and shape)."""
    tensors = {n: codec.encode_tensor(a, codec.MSGPACK) for n, a in inputs.items()}
    return msgpack.packb({"inputs": tensors, "parameters": parameters}, use_bin_type=True)


def wrong_dtype(feeds: dict[str, np.ndarray]) -> tuple[str, bytes]:
    """The valid request with its smallest float32 input (not bev) sent as int64: its name and the body."""
    inputs, params = wire.split_feeds(feeds)
    name = min((n for n, a in inputs.items() if a.dtype == np.float32 and n != "bev"), key=lambda n: inputs[n].size)
    return name, v1_msgpack({**inputs, name: inputs[name].astype(np.int64)}, params)


def wrong_shape(feeds: dict[str, np.ndarray]) -> bytes:
    """The valid request with one bev channel too few (the channel count is fixed by the graph)."""
    inputs, params = wire.split_feeds(feeds)
    return v1_msgpack({**inputs, "bev": inputs["bev"][:, :-1]}, params)


# -- the kinds ----------------------------------------------------------------------------------------------------
def kinds(
    feeds: dict[str, np.ndarray], model: str, env: dict[str, str], bomb_bytes: int, foreign_key: str
) -> tuple[list[Kind], list[str]]:
    """Every hostile kind the server under test can be sent, and a note for each kind skipped."""
    predict = f"/v1/models/{model}/predict"
    valid = wire.msgpack_body(feeds).data
    timeout_s = float(setting(env, "body_timeout_s"))
    limit = int(setting(env, "max_body_bytes"))
    dtype_input, dtype_body = wrong_dtype(feeds)

    def v1(name: str, what: str, fmt: str, body: bytes, status: int, text: str) -> Kind:
        return Kind(name, what, post(predict, fmt, body), status, text)

    out = [
        v1(
            "msgpack-bomb",
            f"array32 of {bomb_bytes - 5} empty maps",
            codec.MSGPACK,
            msgpack_bomb(bomb_bytes),
            400,
            "body:",
        ),
        v1("json-flat-bomb", f"{JSON_ITEMS} zeros as bev", codec.JSON, json_flat_bomb(JSON_ITEMS), 413, "body:"),
        v1("json-deep", f"bev nested {DEPTH} lists deep", codec.JSON, json_deep(DEPTH), 400, "body:"),
        v1("wrong-dtype", f"{dtype_input} as int64", codec.MSGPACK, dtype_body, 422, f"inputs.{dtype_input}.dtype"),
        v1("wrong-shape", "bev with one channel too few", codec.MSGPACK, wrong_shape(feeds), 422, "inputs.bev"),
        v1("truncated-msgpack", "the valid body cut in half", codec.MSGPACK, valid[: len(valid) // 2], 400, "body:"),
        Kind(
            "oversize-length",
            f"Content-Length {limit + 1}, no body",
            head("POST", predict, codec.MSGPACK, limit + 1),
            413,
            "PLANS_MAX_BODY_BYTES",
        ),
        Kind(
            "stalled-upload",
            f"the valid body's length declared, {min(STALL_BYTES, len(valid) // 2)} bytes sent, then nothing",
            head("POST", predict, codec.MSGPACK, len(valid)) + valid[: min(STALL_BYTES, len(valid) // 2)],
            408,
            "PLANS_BODY_TIMEOUT_S",
            (timeout_s - 0.5, timeout_s + 5.0),  # the bound: closed within PLANS_BODY_TIMEOUT_S + 5 s
        ),
    ]
    out += connection_kinds(env)
    out += grpc_kinds(model, env, bomb_bytes)
    if setting(env, "shared_memory").lower() not in TRUE:
        return out, ["shm-foreign-key, shm-absent-object, shm-over-read: skipped, the server has shared memory off"]
    prefix = setting(env, "shm_key_prefix")
    token = env.get("PLANS_SHM_TOKEN")
    extra = f"Plans-Shm-Token: {token}\r\n" if token else ""
    for name, key, what in (
        ("shm-foreign-key", foreign_key, f"a real /dev/shm object outside {prefix!r}"),
        ("shm-absent-object", f"{prefix}bench_absent_{os.getpid()}", f"a key under {prefix!r} naming no object"),
    ):
        body = json.dumps({"key": key, "byte_size": 64}).encode()
        path = f"/v2/systemsharedmemory/region/{name}-{os.getpid()}/register"
        out.append(
            Kind(name, what, head("POST", path, codec.JSON, len(body), extra) + body, 403, "may not be registered")
        )
    out.append(shm_overread(model, prefix, extra))
    return out, []


# -- shared-memory over-read (issue 22): a small body naming huge ranges of a registered sparse object -------------
OVERREAD_INPUTS, GIB = ("x1", "x2", "x3"), 1 << 30
_overreads = itertools.count()  # a region and an object of its own per exchange: several may be in flight


def overread_body(region: str) -> bytes:
    """A v1 JSON body of about 250 bytes naming three unknown inputs of 1 GiB each, back to back in `region`."""
    inputs = {
        n: {"dtype": "uint8", "shape": [GIB], "shm": region, "offset": i * GIB} for i, n in enumerate(OVERREAD_INPUTS)
    }
    return json.dumps({"inputs": inputs}).encode()


def shm_overread(model: str, prefix: str, extra: str) -> Kind:
    """Register a sparse 3 GiB object (no page written), send `overread_body` naming it, unregister, unlink: the
    answer must be the 400 for the first unknown input, given before any byte is read."""
    predict = f"/v1/models/{model}/predict"
    register = "/v2/systemsharedmemory/region/{}/{}"

    async def run(host: str, port: int, data: bytes, timeout_s: float) -> tuple[int, bytes, float]:
        n = next(_overreads)
        region, key = f"bench-overread-{os.getpid()}-{n}", f"{prefix}bench_overread_{os.getpid()}_{n}"
        path = SHM_DIR / key.lstrip("/")
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, len(OVERREAD_INPUTS) * GIB)
        finally:
            os.close(fd)
        try:
            body = json.dumps({"key": key, "byte_size": len(OVERREAD_INPUTS) * GIB}).encode()
            status, answer, seconds = await exchange(
                host,
                port,
                head("POST", register.format(region, "register"), codec.JSON, len(body), extra) + body,
                timeout_s,
            )
            if status == 200:
                status, answer, seconds = await exchange(
                    host, port, post(predict, codec.JSON, overread_body(region)), timeout_s
                )
                await exchange(
                    host, port, head("POST", register.format(region, "unregister"), codec.JSON, 0, extra), timeout_s
                )
            return status, answer, seconds
        finally:
            path.unlink(missing_ok=True)

    what = f"{len(OVERREAD_INPUTS)} unknown 1 GiB inputs over a registered sparse object, in a 250-byte body"
    return Kind(
        "shm-over-read",
        what,
        post(predict, codec.JSON, overread_body("REGION")),
        400,
        "inputs.x1: unknown input",
        exchange=run,
    )


# -- connection-level kinds (issue 22): what a client does with the connection rather than the body ----------------
def connection_kinds(env: dict[str, str]) -> list[Kind]:
    """A header flood (no token), a connection that sends nothing, and a reader that never takes its answers."""
    flood = 16 * int(setting(env, "max_header_bytes"))
    idle_s, send_s = float(setting(env, "idle_timeout_s")), float(setting(env, "send_timeout_s"))
    gets = f"GET {ASSET} HTTP/1.1\r\nHost: plans\r\n\r\n".encode() * PIPELINED
    return [
        Kind(
            "header-flood",
            f"{flood} bytes of 1 KiB headers on a probe route, no token",
            header_flood("/v2/health/ready", flood),
            431,
            "PLANS_MAX_HEADER",
            exchange=keeping_answer,
        ),
        Kind("idle-connection", "a connection that sends nothing", b"", 0, "", (idle_s - 0.5, idle_s + 5.0)),
        Kind(
            "slow-reader",
            f"{PIPELINED} pipelined GETs of {ASSET}, nothing read for PLANS_SEND_TIMEOUT_S + 2 s",
            gets,
            200,
            "cut by the server",
            exchange=slow_reader(send_s + 2.0),
        ),
    ]


def header_flood(path: str, total: int) -> bytes:
    """A GET of `path` whose headers run to `total` bytes, 1 KiB each."""
    line = b"X-Flood: " + b"f" * 1013 + b"\r\n"
    return f"GET {path} HTTP/1.1\r\nHost: plans\r\n".encode() + line * (total // len(line)) + b"\r\n"


async def raw_exchange(
    host: str, port: int, data: bytes, timeout_s: float, rcvbuf: int = 0, unread_s: float = 0.0
) -> tuple[bytes, bool]:
    """Send `data`, read nothing for `unread_s`, then read until closed: (what arrived, whether it ended in a
    reset). A reset loses nothing read before it, unlike a stream reader's (a server that refuses mid-flood
    answers, then closes with the flood unread, which resets)."""
    loop = asyncio.get_running_loop()
    sock = socket.socket()
    sock.setblocking(False)
    if rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    chunks, reset = [], False
    try:
        async with asyncio.timeout(timeout_s):
            await loop.sock_connect(sock, (host, port))
            try:
                await loop.sock_sendall(sock, data)
            except (BrokenPipeError, ConnectionResetError):
                pass  # refused and closed before all was sent: the answer is there
            await asyncio.sleep(unread_s)
            while chunk := await loop.sock_recv(sock, 1 << 20):
                chunks.append(chunk)
    except ConnectionResetError:
        reset = True
    finally:
        sock.close()
    return b"".join(chunks), reset


async def keeping_answer(host: str, port: int, data: bytes, timeout_s: float) -> tuple[int, bytes, float]:
    """`exchange`, keeping an answer that a reset follows."""
    start = time.perf_counter()
    try:
        raw, _ = await raw_exchange(host, port, data, timeout_s)
    except (TimeoutError, OSError):
        return 0, b"", time.perf_counter() - start
    return (*status_and_body(raw), time.perf_counter() - start)


def slow_reader(unread_s: float) -> Exchange:
    """A client with a 4 KiB receive buffer that reads nothing for `unread_s`, then everything: its `error` says
    whether the server cut the answers short (its send deadline) or they all came."""

    async def run(host: str, port: int, data: bytes, timeout_s: float) -> tuple[int, bytes, float]:
        start = time.perf_counter()
        try:
            raw, reset = await raw_exchange(host, port, data, timeout_s, rcvbuf=4096, unread_s=unread_s)
        except (TimeoutError, OSError):
            return 0, b"", time.perf_counter() - start
        status, _ = status_and_body(raw)
        heads = raw.count(b"HTTP/1.1 200 ")
        seen = f"{heads} of {PIPELINED} answers began" + (", then a reset" if reset else "")
        verdict = f"cut by the server: {seen}" if reset or heads < PIPELINED else f"not cut: {seen}"
        return status, json.dumps({"error": verdict}).encode(), time.perf_counter() - start

    return run


def status_and_body(raw: bytes) -> tuple[int, bytes]:
    """The status of the first answer in `raw` (0: none) and what follows its head."""
    top, _, body = raw.partition(b"\r\n\r\n")
    code = top.split(b" ", 2)[1] if top.startswith(b"HTTP/1.1 ") else b""
    return int(code) if code.isdigit() else 0, body


def judge(kind: Kind, status: int, error: str, elapsed_s: float) -> str | None:
    """What is wrong with an answer to `kind`, or None when it is the expected one."""
    if status != kind.status:
        return f"status {status or 'none'}, expected {kind.status}"
    if kind.text not in error:
        return f"error {error[:100]!r} does not name {kind.text!r}"
    if kind.within_s is not None and not kind.within_s[0] <= elapsed_s <= kind.within_s[1]:
        return f"answered and closed after {elapsed_s:.2f} s, expected {kind.within_s[0]:g} to {kind.within_s[1]:g} s"
    return None


async def exchange(host: str, port: int, data: bytes, timeout_s: float) -> tuple[int, bytes, float]:
    """Send `data` on a new connection and read until the server closes it: (status, body, seconds); status 0
    when no answer came within `timeout_s`."""
    start = time.perf_counter()
    try:
        async with asyncio.timeout(timeout_s):
            reader, writer = await asyncio.open_connection(host, port)
            try:
                writer.write(data)
                try:
                    await writer.drain()
                except OSError:  # answered and closed before all was sent: the answer may still be there
                    pass
                raw = await reader.read()
            finally:
                writer.close()
    except (TimeoutError, OSError):
        return 0, b"", time.perf_counter() - start
    return (*status_and_body(raw), time.perf_counter() - start)


def error_of(body: bytes) -> str:
    """The `error` of a JSON error answer (every error of the service is `{"error": "..."}`), else its start."""
    try:
        return str(json.loads(body).get("error", ""))
    except (ValueError, AttributeError):
        return body[:200].decode(errors="replace")


def valid_answers(metrics: str, model: str) -> int:
    """`model`'s count of 200 answers in a Prometheus text exposition (labels in any order; 0 before the first)."""
    for line in metrics.splitlines():
        name, _, rest = line.partition("{")
        labels, _, value = rest.partition("} ")
        if name == "plans_request_total" and {f'model="{model}"', 'status="200"'} <= set(labels.split(",")):
            return int(float(value))
    return 0


class Mix:
    """Hostile requests at `share` of all requests, paced to the valid answers the server counts, in a thread."""

    def __init__(
        self,
        url: str,
        feeds: dict[str, np.ndarray],
        env: dict[str, str],
        model: str,
        share: float,
        bomb_bytes: int = 8 << 20,
        max_inflight: int = 64,  # stalled uploads hold a slot for PLANS_BODY_TIMEOUT_S each
        tick_s: float = 0.5,
    ) -> None:
        host, port = url.removeprefix("http://").split(":")
        self.host, self.port, self.model = host, int(port), model
        self.ratio = share / (1.0 - share)  # hostile per valid request
        self.max_inflight, self.tick_s = max_inflight, tick_s
        self.foreign = foreign_path(os.getpid())  # outside any sensible PLANS_SHM_KEY_PREFIX
        self.kinds: list[Kind] = []
        self.skipped: list[str] = []
        if share > 0:  # share 0: a Mix that sends nothing, so that the soak has one code path
            self.kinds, self.skipped = kinds(feeds, model, env, bomb_bytes, "/" + self.foreign.name)
        deadlines = ("body_timeout_s", "idle_timeout_s", "send_timeout_s")
        self.answer_s = max(float(setting(env, d)) for d in deadlines) + 17.0  # the slowest kind's bound, with room
        self.records: list[Record] = []
        self.sent: Counter[int] = Counter()  # per slice
        self.metrics_failures = 0
        self.slice, self._stopping = -1, False
        self._base: int | None = None  # the valid count at the start of the slice
        self._last: int | None = None  # the valid count last read
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Mix:
        if self.kinds:
            self.foreign.write_bytes(b"\0" * 64)
            self.loop = asyncio.new_event_loop()
            self._thread = threading.Thread(target=self.loop.run_until_complete, args=(self._main(),), daemon=True)
            self._thread.start()
        return self

    def begin(self, index: int) -> None:
        """Slice `index` starts: the share is kept from here on against this slice's valid answers."""
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._begin, index)

    def _begin(self, index: int) -> None:
        # counted from the last count read (up to a tick old): the valid answers since then, which the old slice
        # has not matched, are matched in this one; None before the first read
        self.slice, self._base = index, self._last

    def __exit__(self, *exc: object) -> None:
        if self.loop is None or self._thread is None:
            return
        self.loop.call_soon_threadsafe(setattr, self, "_stopping", True)
        self._thread.join(timeout=self.answer_s + 10)
        self.foreign.unlink(missing_ok=True)
        if not self._thread.is_alive():
            self.loop.close()

    async def _main(self) -> None:
        """Each tick: read the valid count, then send what is due, as fast as `max_inflight` slots free up."""
        slots, pending = asyncio.Semaphore(self.max_inflight), set()
        cycle = itertools.cycle(self.kinds)
        loop = asyncio.get_running_loop()
        while not self._stopping:
            tick_end = loop.time() + self.tick_s
            valid = await self._valid_answers()
            if valid is not None:
                self._last = valid
                if self._base is None:
                    self._base = valid
            due = 0 if valid is None else round(self.ratio * (valid - self._base)) - self.sent[self.slice]
            while due > 0 and not self._stopping:
                try:
                    async with asyncio.timeout(max(tick_end - loop.time(), 0.001)):
                        await slots.acquire()
                except TimeoutError:
                    break  # every slot busy for the whole tick: the share falls short, and the table says so
                task = asyncio.create_task(self._one(self.slice, next(cycle)))
                pending.add(task)
                task.add_done_callback(lambda t: (pending.discard(t), slots.release()))
                self.sent[self.slice] += 1
                due -= 1
            await asyncio.sleep(max(tick_end - loop.time(), 0.0))
        if pending:
            await asyncio.wait(pending, timeout=self.answer_s)

    async def _one(self, index: int, kind: Kind) -> None:
        status, body, seconds = await (kind.exchange or exchange)(self.host, self.port, kind.data, self.answer_s)
        bad = judge(kind, status, error_of(body), seconds)
        self.records.append(Record(index, kind.name, status, seconds * 1e3, bad))

    async def _valid_answers(self) -> int | None:
        """The server's count of this model's 200 answers (None when /metrics could not be read)."""
        status, text, _ = await exchange(self.host, self.port, head("GET", "/metrics", "text/plain", 0), 10.0)
        if status != 200:
            self.metrics_failures += 1
            return None
        return valid_answers(text.decode(errors="replace"), self.model)


def by_kind(kinds: list[Kind], records: list[Record]) -> list[dict]:
    """One row per kind: sent, as expected, the statuses seen, latency, and the first wrong answer."""
    rows = []
    for kind in kinds:
        mine = [r for r in records if r.kind == kind.name]
        bad = [r for r in mine if r.bad is not None]
        ms = [r.ms for r in mine]
        rows.append(
            {
                "kind": kind.name,
                "what": kind.what,
                "expected": kind.status,
                "sent": len(mine),
                "as_expected": len(mine) - len(bad),
                "bad": len(bad),
                "statuses": dict(sorted(Counter(r.status for r in mine).items())),
                "p50_ms": float(np.median(ms)) if ms else None,
                "max_ms": max(ms) if ms else None,
                "first_bad": bad[0].bad if bad else None,
            }
        )
    return rows


def markdown(rows: list[dict]) -> str:
    cols = [
        ("kind", "kind", "s"),
        ("sent as", "what", "s"),
        ("expected", "expected", "d"),
        ("sent", "sent", "d"),
        ("as expected", "as_expected", "d"),
        ("wrong", "bad", "d"),
        ("p50 ms", "p50_ms", ".1f"),
        ("max ms", "max_ms", ".1f"),
    ]
    text = report.table(rows, cols)
    wrong = [f"- {r['kind']}: {r['first_bad']}" for r in rows if r["first_bad"]]
    return text + ("\n\nFirst wrong answer of each kind:\n" + "\n".join(wrong) if wrong else "")


def foreign_path(pid: int) -> Path:
    """Where a Mix of process `pid` keeps its foreign shared-memory object (the tests check it is gone)."""
    return SHM_DIR / f"bench_foreign_{pid}"


# -- gRPC kinds (issue 22): ModelInfer bombs and a flood, on the server's gRPC port ---------------------------------
GRPC_INFER = "/inference.GRPCInferenceService/ModelInfer"
GRPC_STATUS = {"OK": 200, "INVALID_ARGUMENT": 400, "NOT_FOUND": 404, "RESOURCE_EXHAUSTED": 413, "UNAVAILABLE": 503}
GRPC_FLOOD_CALLS = 16  # concurrent calls in one flood: several times the two messages the server reads at once


def pb_field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field (payloads here stay under 2**63)."""
    return pb_varint(number << 3 | 2) + pb_varint(len(payload)) + payload


def pb_varint(value: int) -> bytes:
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    return bytes([*out, value])


def grpc_field_bomb(size: int) -> bytes:
    """`size` bytes of ModelInferRequest made of 2-byte fields (empty model names): one field per 2 bytes sent."""
    return b"\x0a\x00" * (size // 2)


def grpc_typed_bomb(model: str, values: int) -> bytes:
    """One INT64 input of `values` zeros as packed int64_contents: one byte sent per value."""
    head = pb_field(1, b"bev") + pb_field(2, b"INT64") + pb_field(3, pb_varint(values))
    return pb_field(1, model.encode()) + pb_field(5, head + pb_field(5, pb_field(3, bytes(values))))


def grpc_unserved(model: str, size: int) -> bytes:
    """A `size`-byte raw tensor for a model the server does not serve: read whole, then NOT_FOUND."""
    return pb_field(1, f"{model}-not-served".encode()) + pb_field(7, bytes(size))


async def grpc_calls(address: str, message: bytes, calls: int, timeout_s: float) -> list[tuple[str, str]]:
    """`calls` concurrent ModelInfer calls of the serialized `message` on one channel: (code, details) of each."""
    import grpc  # here: only the gRPC kinds need it

    options = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]
    async with grpc.aio.insecure_channel(address, options=options) as channel:
        method = channel.unary_unary(GRPC_INFER)

        async def one() -> tuple[str, str]:
            try:
                await method(message, timeout=timeout_s)
                return "OK", ""
            except grpc.aio.AioRpcError as exc:
                return exc.code().name, exc.details() or ""

        return list(await asyncio.gather(*(one() for _ in range(calls))))


def grpc_exchange(port: int, message: bytes, calls: int = 1, refused: str = "") -> Exchange:
    """Send `message` in `calls` concurrent calls to gRPC `port` (the host is the HTTP one). The answer judged is
    the HTTP status of the first call's code (GRPC_STATUS) and its details; in a flood, a call refused UNAVAILABLE
    naming `refused` is as expected too, and the first call answered otherwise is the one judged."""

    async def send(host: str, _: int, data: bytes, timeout_s: float) -> tuple[int, bytes, float]:
        start = time.perf_counter()
        try:
            answers = await grpc_calls(f"{host}:{port}", message, calls, timeout_s)
        except Exception as exc:  # the channel itself failed: no answer
            return 0, repr(exc).encode(), time.perf_counter() - start
        judged = [a for a in answers if not (refused and a[0] == "UNAVAILABLE" and refused in a[1])] or answers
        code, text = judged[0]
        return GRPC_STATUS.get(code, 0), json.dumps({"error": text}).encode(), time.perf_counter() - start

    return send


def grpc_kinds(model: str, env: dict[str, str], bomb_bytes: int) -> list[Kind]:
    """The gRPC kinds, when `env` names the server's gRPC port (PLANS_GRPC_PORT; none when it is 0 or unnamed).

    A field bomb and a typed-contents bomb (each refused from its bytes, before protobuf parses it), and a flood:
    GRPC_FLOOD_CALLS concurrent calls of `bomb_bytes` for a model not served, each NOT_FOUND once read or
    UNAVAILABLE naming the budget; its messages are dropped once read, so the valid traffic keeps its room."""
    port = int(env.get("PLANS_GRPC_PORT", "0"))
    if port == 0:
        return []
    values = codec.JSON_MAX_ITEMS + 1  # one typed value over the bound
    flood = grpc_exchange(port, grpc_unserved(model, bomb_bytes), GRPC_FLOOD_CALLS, "PLANS_MAX_INFLIGHT_BYTES")
    return [
        Kind(
            "grpc-field-bomb",
            f"ModelInfer of {bomb_bytes // 2} 2-byte fields",
            b"",
            400,
            "protobuf fields",
            exchange=grpc_exchange(port, grpc_field_bomb(bomb_bytes)),
        ),
        Kind(
            "grpc-typed-bomb",
            f"{values} int64_contents zeros",
            b"",
            413,
            "int64_contents",
            exchange=grpc_exchange(port, grpc_typed_bomb(model, values)),
        ),
        Kind(
            "grpc-flood",
            f"{GRPC_FLOOD_CALLS} concurrent {bomb_bytes}-byte calls",
            b"",
            404,
            "not-served",
            exchange=flood,
        ),
    ]
