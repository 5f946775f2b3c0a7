"""`plans-bench checks`: what each defence of issue 14 costs a valid request, timed in process.

For a valid B=1 request of the preset (wote: 1 MB of msgpack) and its V2 binary twin, each piece of the hot path
that issue 14 added is timed with `time.perf_counter_ns` next to the plain version it replaced, where there is
one: the structure-bounded msgpack decode against `msgpack.unpackb`, the decode's hop off the event loop against
decoding inline, the admission budget and middleware against none, the header deadline's timer, the bounded JSON
parse of the V2 header against `json.loads`, the strict V2 JSON check of a small tensor against `np.asarray`, the
JSON size scan of a v1 JSON body; and for shared memory, on a real /dev/shm object the bench creates and removes:
the key-prefix and owner checks of a registration, a request's lease, and an input read through the descriptor
against a copy out of a mapping. Each figure is the median over `runs` runs of the mean of a run's calls; a run
lasts about `target_ms`. `share` is the added cost over the B=1 p50 of `bench/results/latency.json`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import mmap
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
from opentelemetry.sdk.trace.export import SpanExporter, SpanExportResult

from bench import cli, graphs, report, wire
from bench.soak import Options as SoakOptions
from bench.soak import request_feeds
from model.contract import V2_HEADER
from service import codec
from service.admission import Admission, Budget
from service.decode_pool import DecodePool
from service.shm import Lease, Registry
from service.shm_region import OPEN_FLAGS, SHM_DIR, Policy
from service.tracing import Tracing

LATENCY = Path("bench/results/latency.json")
P50_PATHS = {"msgpack": "service msgpack", "v2": "service v2", "json": "service json", "shm": "service shm"}


@dataclass
class Options:
    preset: str = "wote"
    runs: int = 31
    target_ms: float = 20.0  # one run's length: calls per run are sized to it
    latency: Path = LATENCY  # where the p50 of each path at B=1 is read
    tiny: bool = False
    out: Path = Path("bench/results")
    name: str = "checks"
    command: tuple[str, ...] | None = None


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "checks")
    cli.add_shared(p, "preset")
    p.add_argument("--runs", type=int, default=31, help="timed runs per check (the median is reported)")
    p.add_argument("--target-ms", type=float, default=20.0, help="length of one run")
    p.add_argument("--latency", type=Path, default=LATENCY, help="latency results to take each path's B=1 p50 from")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    run(
        Options(
            preset=args.preset,
            runs=args.runs,
            target_ms=args.target_ms,
            latency=args.latency,
            **cli.results(args, command),
        )
    )
    cli.print_markdown(args)


@dataclass(frozen=True)
class Check:
    """One defence: `checked` does what the service does now, `plain` what it did (or would do) without it."""

    name: str
    path: str  # the request path it is on: msgpack, v2, json, shm (P50_PATHS), v2 json, or both (msgpack and v2)
    checked: Callable[[], object]
    plain: Callable[[], object] | None = None  # None: the whole cost is the check's
    plain_is: str = "nothing"
    per: str = "request"  # or "registration": paid once per shared-memory region, not per request
    is_async: bool = False  # a coroutine function, timed on a running loop


@dataclass
class Timer:
    """Mean per-call time of a function over runs of `target_ms`, the median of `runs` runs, in microseconds."""

    runs: int
    target_ms: float
    loop: asyncio.AbstractEventLoop = field(default_factory=asyncio.new_event_loop)

    def _batch_ns(self, fn: Callable[[], object], calls: int, is_async: bool) -> int:
        if not is_async:
            start = time.perf_counter_ns()
            for _ in range(calls):
                fn()
            return time.perf_counter_ns() - start

        async def batch() -> int:
            start = time.perf_counter_ns()
            for _ in range(calls):
                await fn()
            return time.perf_counter_ns() - start

        return self.loop.run_until_complete(batch())

    def calls_per_run(self, fn: Callable[[], object], is_async: bool) -> int:
        one = max(self._batch_ns(fn, 1, is_async), self._batch_ns(fn, 1, is_async), 1)  # the second: warm
        return max(1, min(100_000, int(self.target_ms * 1e6 / one)))

    def pair(self, check: Check) -> dict[str, float | int | None]:
        """Checked and plain per-call us in alternating runs (so that drift hits both), and their difference: the
        median of the runs' differences and half their interquartile range (the noise it carries)."""
        calls = self.calls_per_run(check.checked, check.is_async)
        checked, plain = [], []
        for _ in range(self.runs):
            checked.append(self._batch_ns(check.checked, calls, check.is_async) / calls / 1e3)
            if check.plain is not None:
                plain.append(self._batch_ns(check.plain, calls, check.is_async) / calls / 1e3)
        added = np.subtract(checked, plain) if plain else np.array(checked)
        q1, q3 = np.percentile(added, [25, 75])
        return {
            "checked_us": float(np.median(checked)),
            "plain_us": float(np.median(plain)) if plain else None,
            "added_us": float(np.median(added)),
            "added_noise_us": float(q3 - q1) / 2,
            "calls_per_run": calls,
        }


# -- the checks --------------------------------------------------------------------------------------------------
def decode_checks(msgpack_body: bytes, v2_body: bytes, v2_header: int, json_body: bytes) -> list[Check]:
    """The body decoders' bounds, on the valid bodies."""
    header = v2_body[:v2_header]
    scores = [0.25] * 256  # a small V2 JSON tensor: one row of 256 anchor scores
    return [
        Check(
            "msgpack decode, structure-bounded (codec.load_msgpack)",
            "msgpack",
            lambda: codec.load_msgpack(msgpack_body),
            lambda: msgpack.unpackb(msgpack_body, raw=False),
            "msgpack.unpackb(raw=False)",
        ),
        Check(
            "V2 JSON header parse, bounded (codec.load_json)",
            "v2",
            lambda: codec.load_json(header),
            lambda: json.loads(header),
            "json.loads",
        ),
        Check(
            "V2 JSON data, strict: 256 FP32 values (flat_numbers + numbers_array)",
            "v2 json",
            lambda: codec.numbers_array("f", codec.flat_numbers("f", scores)[0], np.dtype(np.float32)),
            lambda: np.asarray(scores, dtype=np.float32),
            "np.asarray(values, float32)",
        ),
        Check(
            f"JSON size scan of a v1 JSON body ({len(json_body) >> 10} KiB, codec.check_json_size)",
            "json",
            lambda: codec.check_json_size(json_body),
        ),
    ]


def admission_checks(body: bytes, model: str) -> list[Check]:
    """The admission budget, the middleware around a request, the decode's thread hop, the header deadline."""
    budget = Budget(512, 4 << 30)
    nbytes = len(body)

    def admit() -> None:  # what Admission does to the budget for one request
        if budget.refusal(nbytes) is None:
            budget.requests += 1
            budget.bytes += nbytes
            budget.requests -= 1
            budget.bytes -= nbytes

    scope = {
        "type": "http",
        "path": f"/v1/models/{model}/predict",
        "headers": [(b"content-type", codec.MSGPACK.encode()), (b"content-length", str(nbytes).encode())],
    }
    message = {"type": "http.request", "body": body, "more_body": False}

    async def receive() -> dict:
        return message

    async def send(_: dict) -> None:
        return None

    async def app(scope: dict, receive, send) -> None:  # an app that only reads its body
        await receive()

    middleware = Admission(app, budget=budget, body_timeout_s=30.0, max_body_bytes=64 << 20, queue_full=lambda _: False)
    pool = DecodePool(threshold_bytes=1 << 20, concurrency=2)
    offloaded = nbytes >= pool.threshold_bytes

    def noop() -> None:
        return None

    async def timer() -> None:  # HeaderDeadline: one timer armed at a request's first byte, cancelled at its headers
        asyncio.get_running_loop().call_later(30.0, noop).cancel()

    async def bare() -> None:
        return None

    return [
        Check("admission budget: check, acquire, release (Budget)", "both", admit),
        Check(
            "admission middleware around one request (budget, queue check, body-chunk deadline)",
            "both",
            lambda: middleware(scope, receive, send),
            lambda: app(scope, receive, send),
            "the app alone",
            is_async=True,
        ),
        Check(
            f"decode off the event loop (DecodePool: semaphore + thread hop; this body is "
            f"{'' if offloaded else 'not '}offloaded)",
            "both",
            lambda: pool.run(nbytes, noop),
            lambda: pool.run(0, noop),
            "the same no-op decode inline",
            is_async=True,
        ),
        Check(
            "header deadline: timer armed and cancelled (HeaderDeadline)",
            "both",
            timer,
            bare,
            "an empty coroutine",
            is_async=True,
        ),
    ]


def shm_checks(path: Path, size: int, registry: Registry) -> list[Check]:
    """Registration checks and a request's costs, on the real object at `path` registered as region "checks"."""
    key, policy = "/" + path.name, registry.policy

    def policy_open() -> None:
        os.close(policy.open(key, 0, size, read_only=False)[0])

    def plain_open() -> None:
        os.close(os.open(path, os.O_RDWR | OPEN_FLAGS))

    def lease() -> None:  # what a request naming one region holds from its parsing to its answer
        held = Lease(registry)
        held.reserve("f", "checks", 0, 8)
        held.release()

    region = registry.regions["checks"]
    fd = os.open(path, os.O_RDONLY)
    mapped = mmap.mmap(fd, size, prot=mmap.PROT_READ)
    os.close(fd)
    return [
        Check("shm key-prefix check (Policy.check_key)", "shm", lambda: policy.check_key(key), per="registration"),
        Check(
            "shm owner check: open, fstat, uid (Policy.open)",
            "shm",
            policy_open,
            plain_open,
            "os.open + close",
            per="registration",
        ),
        Check("shm lease of one region (Lease: table generation read, shared flock, release)", "shm", lease),
        Check(
            f"shm input read through the descriptor ({size >> 10} KiB, os.preadv)",
            "shm",
            lambda: region.read("f", 0, size),
            lambda: np.frombuffer(mapped, np.uint8).copy(),
            "a copy out of an mmap",
        ),
    ]


# -- the run -----------------------------------------------------------------------------------------------------
class Dropped(SpanExporter):
    """A span exporter that keeps nothing: the cost measured is the service's, not a collector's."""

    def export(self, spans: object) -> SpanExportResult:
        return SpanExportResult.SUCCESS


def tracing_checks() -> list[Check]:
    """What tracing adds to one request (its server span and four stages, as service.runtime and the handlers make
    them): off (the default), and sampling 1% of traces (issue 24: < 2% and < 3% of the B=1 p50)."""

    def one_request(tracing: Tracing) -> Callable[[], None]:
        def traced() -> None:
            with tracing.request("wote", "http", {}) as span:
                with tracing.stage(span, "decode"):
                    pass
                now = time.perf_counter()
                tracing.past(span, "queue", now, now)
                tracing.past(span, "compute", now, now)
                with tracing.stage(span, "encode"):
                    pass

        return traced

    return [
        Check("tracing off (PLANS_TRACE_SAMPLE=0)", "both", one_request(Tracing(0.0))),
        Check("tracing at 1% (PLANS_TRACE_SAMPLE=0.01)", "both", one_request(Tracing(0.01, exporter=Dropped()))),
    ]


def p50s(latency: Path, preset: str) -> dict[str, float]:
    """Each path's B=1 median (ms) of the preset in the latency results; empty when there are none."""
    try:
        rows = json.loads(latency.read_text())["rows"]
    except (OSError, ValueError, KeyError):
        return {}
    by_path = {r["path"]: r["median_ms"] for r in rows if r["preset"] == preset and r["batch"] == 1}
    return {p: by_path[name] for p, name in P50_PATHS.items() if name in by_path}


def row(check: Check, timer: Timer, p50: dict[str, float]) -> dict:
    timed = timer.pair(check)
    added = timed["added_us"]
    own = p50.get("msgpack" if check.path == "both" else check.path) if check.per == "request" else None
    base = p50.get("msgpack") if check.per == "request" else None
    return {
        "check": check.name,
        "path": check.path,
        "per": check.per,
        "plain_is": check.plain_is,
        **timed,
        "share_of_msgpack_p50": added / (base * 1e3) if base else None,
        "path_p50_ms": own,
        "share_of_path_p50": added / (own * 1e3) if own else None,
    }


def run(opts: Options) -> dict:
    head = report.header(opts.command)  # the load average before the timing
    root = graphs.prepare(opts.preset, opts.tiny).root
    feeds, outputs = request_feeds(root, SoakOptions(preset=opts.preset))
    body = wire.msgpack_body(feeds).data
    v2 = wire.v2_body(feeds, outputs)
    v2_header = int(v2.header.removeprefix(f"{V2_HEADER}: "))
    inputs = {n: a for n, a in feeds.items() if n != "lam"}
    shm_size = max(a.nbytes for a in inputs.values())  # the largest input (bev), as a client would place it
    path = SHM_DIR / f"plans_bench_checks_{os.getpid()}"
    path.write_bytes(b"\0" * shm_size)
    registry = Registry(Policy())
    timer = Timer(opts.runs, opts.target_ms)
    p50 = p50s(opts.latency, opts.preset)
    try:
        registry.register("checks", {"key": "/" + path.name, "byte_size": shm_size})
        checks = [
            *decode_checks(body, v2.data, v2_header, wire.json_body(feeds).data),
            *admission_checks(body, opts.preset),
            *shm_checks(path, shm_size, registry),
            *tracing_checks(),
        ]
        rows = [row(c, timer, p50) for c in checks]
    finally:
        registry.close()
        path.unlink(missing_ok=True)
        timer.loop.close()
    result = head | {
        "preset": opts.preset,
        "tiny": opts.tiny,
        "request_bytes": {"msgpack": len(body), "v2": len(v2.data), "v2_header": v2_header},
        "runs": opts.runs,
        "target_ms": opts.target_ms,
        "p50_ms": p50,
        "latency_results": str(opts.latency),
        "rows": rows,
    }
    report.write(opts.out, opts.name, result, markdown(result))
    return result


def markdown(result: dict) -> str:
    p50 = result["p50_ms"]
    ref = f"{p50['msgpack']:.2f} ms" if "msgpack" in p50 else "not measured"
    head = (
        f"What each defence of issue 14 costs a valid {result['preset']} B=1 request "
        f"({result['request_bytes']['msgpack']} bytes of msgpack; V2 binary {result['request_bytes']['v2']} bytes, "
        f"its JSON header {result['request_bytes']['v2_header']}), in process: the median of {result['runs']} runs "
        f"of ~{result['target_ms']:g} ms each. `added` is the median over the runs of the checked time less the plain "
        "one (the whole time where there is no plain version), `+-` half the interquartile range of those "
        f"differences: an added cost within it is noise. Its share is of the B=1 msgpack p50 ({ref}, "
        f"`{result['latency_results']}`) and of the row's own path's p50. Registration rows are paid once per "
        "shared-memory region, not per request."
    )
    if result["tiny"]:
        head += " Tiny graphs (--tiny): a smoke run; its shares of the full-size p50 mean nothing."
    cols = [
        ("check", "check", "s"),
        ("path", "path", "s"),
        ("per", "per", "s"),
        ("checked us", "checked_us", ".2f"),
        ("plain us", "plain_us", ".2f"),
        ("plain is", "plain_is", "s"),
        ("added us", "added_us", ".2f"),
        ("+-", "added_noise_us", ".2f"),
        ("% of msgpack p50", "msgpack_pct", ".3f"),
        ("% of its path's p50", "path_pct", ".3f"),
    ]
    rows = [
        r
        | {
            "msgpack_pct": None if r["share_of_msgpack_p50"] is None else 100 * r["share_of_msgpack_p50"],
            "path_pct": None if r["share_of_path_p50"] is None else 100 * r["share_of_path_p50"],
        }
        for r in result["rows"]
    ]
    return head + "\n\n" + report.table(rows, cols)
