"""`plans-bench breakdown`: where one B=1 request's time goes, stage by stage, from timestamps.

The service runs in this process (one worker: what a lone request meets under `make run`'s defaults, one ORT
thread per session and the idle sessions of PLANS_IDLE_THREADS) with tracing on and every span kept in memory
(service/tracing.py). One client sends the preset's example request over v1 msgpack, sequentially, on one
keep-alive connection, stamping the moment it starts sending and the moment the answer's last byte is in. Per
request the stages, end to end, are: `receive` (client send start -> the server span opens: the request line,
headers and middlewares), `body` (-> decode starts: the body read), `decode` (the protocol's from_v1), `validate`
(-> the job queued: ServingAPI.decode's checks and casts), `queue`, `compute` (the engine call), `handback` (-> the
encode starts: the answer back on the loop, the output dtype cast), `encode` (to_v1), `reply` (-> the span ends)
and `send` (-> the client has the answer's last byte). Each stage's median and mean over the requests; the means
add up to the mean total.
"""

from __future__ import annotations

import argparse
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import uvicorn
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
from opentelemetry.trace import SpanKind

from bench import cli, graphs, report, wire
from bench.soak import Options as SoakOptions
from bench.soak import request_feeds
from service.app import create_app
from service.settings import Settings
from service.tracing import Tracing

STAGES = ("receive", "body", "decode", "validate", "queue", "compute", "handback", "encode", "reply", "send")


@dataclass
class Options:
    preset: str = "wote"
    requests: int = 300
    threads: int = 1  # one ORT thread per session, as each of make run's two workers has
    tiny: bool = False
    out: Path = Path("bench/results")
    name: str = "breakdown"
    command: tuple[str, ...] | None = None


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "breakdown")
    cli.add_shared(p, "preset")
    p.add_argument("--requests", type=int, default=300, help="sequential B=1 requests timed")
    cli.add_shared(p, "threads", threads=1)  # one ORT thread per session, as each of make run's two workers has


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    run(Options(preset=args.preset, requests=args.requests, threads=args.threads, **cli.results(args, command)))
    cli.print_markdown(args)


def serve(settings: Settings, tracing: Tracing) -> tuple[uvicorn.Server, threading.Thread, int]:
    """The app on a free loopback port in a thread, with `tracing`."""
    app = create_app(settings)
    app.state.runtime.tracing = tracing
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.02)
    return server, thread, sock.getsockname()[1]


def exchange(conn: socket.socket, request: bytes) -> tuple[int, int]:
    """Send one request, read its whole answer (Content-Length framed): (send start, last byte) in wall ns."""
    start = time.time_ns()
    conn.sendall(request)
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += conn.recv(1 << 16)
    head, _, rest = buf.partition(b"\r\n\r\n")
    fields = dict(h.partition(b": ")[::2] for h in head.split(b"\r\n")[1:])
    length = int(next(v for k, v in fields.items() if k.lower() == b"content-length"))
    while len(rest) < length:
        rest += conn.recv(1 << 20)
    return start, time.time_ns()


def stages(client: tuple[int, int], spans: list) -> dict[str, float]:
    """One request's stage durations (ms) from the client's stamps and its spans: consecutive, so they add up."""
    (server,) = [s for s in spans if s.kind == SpanKind.SERVER]
    at = {s.name: s for s in spans if s.kind != SpanKind.SERVER}
    marks = [
        client[0],
        server.start_time,
        at["decode"].start_time,
        at["decode"].end_time,
        at["queue"].start_time,
        at["queue"].end_time,
        at["compute"].end_time,
        at["encode"].start_time,
        at["encode"].end_time,
        server.end_time,
        client[1],
    ]
    out = {name: (b - a) / 1e6 for name, a, b in zip(STAGES, marks[:-1], marks[1:], strict=True)}
    out["total"] = (client[1] - client[0]) / 1e6
    return out


def run(opts: Options) -> dict:
    head = report.header(opts.command)
    root = graphs.prepare(opts.preset, opts.tiny).root
    feeds, _ = request_feeds(root, SoakOptions(preset=opts.preset))
    body = wire.msgpack_body(feeds).data
    settings = Settings(models=[opts.preset], model_dir=root, threads=opts.threads, grpc_port=0)
    memory = InMemorySpanExporter()
    tracing = Tracing(1.0, exporter=memory)
    server, thread, port = serve(settings, tracing)
    request = (
        f"POST /v1/models/{opts.preset}/predict HTTP/1.1\r\nHost: bench\r\nContent-Type: application/msgpack\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode() + body
    rows = []
    try:
        with socket.create_connection(("127.0.0.1", port)) as conn:
            for _ in range(20):  # warm: the inline path needs its key timed once
                exchange(conn, request)
            tracing.provider.force_flush()
            memory.clear()
            stamps = [exchange(conn, request) for _ in range(opts.requests)]
        tracing.provider.force_flush()
        by_trace: dict[int, list] = {}
        for span in memory.get_finished_spans():
            by_trace.setdefault(span.context.trace_id, []).append(span)
        traces = sorted(by_trace.values(), key=lambda ss: min(s.start_time for s in ss))
        rows = [stages(c, t) for c, t in zip(stamps, traces, strict=True)]
    finally:
        server.should_exit = True
        thread.join(timeout=15)
    medians = {k: float(np.median([r[k] for r in rows])) for k in (*STAGES, "total")}
    means = {k: float(np.mean([r[k] for r in rows])) for k in (*STAGES, "total")}
    result = head | {
        "preset": opts.preset,
        "requests": opts.requests,
        "threads": opts.threads,
        "idle_threads": settings.idle_threads,
        "inline_alone": settings.inline_alone,
        "body_bytes": len(body),
        "median_ms": medians,
        "mean_ms": means,
        "p90_ms": {k: float(np.percentile([r[k] for r in rows], 90)) for k in (*STAGES, "total")},
    }
    report.write(opts.out, opts.name, result, markdown(result))
    return result


def markdown(result: dict) -> str:
    med, p90, mean = result["median_ms"], result["p90_ms"], result["mean_ms"]
    lines = [
        f"## One B=1 {result['preset']} request over v1 msgpack ({result['body_bytes']} bytes), stage by stage",
        "",
        f"In process, one worker, {result['threads']} ORT thread(s) per session, idle sessions of "
        f"{result['idle_threads']} threads, inline_alone {result['inline_alone']}; median of {result['requests']}.",
        "",
        "| stage | median ms | p90 ms | mean ms | share of the mean total |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {s} | {med[s]:.3f} | {p90[s]:.3f} | {mean[s]:.3f} | {mean[s] / mean['total']:.0%} |" for s in STAGES]
    lines.append(f"| **total (client)** | {med['total']:.3f} | {p90['total']:.3f} | {mean['total']:.3f} | 100% |")
    return "\n".join(lines) + "\n"
