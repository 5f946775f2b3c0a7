"""`plans-bench profile`: where one request's time goes in the server. Starts the service, sends
sequential batch-1 requests over one transport for a bounded time while py-spy samples the server
(every thread, on-CPU samples), and writes the top frames by self and by inclusive samples."""

from __future__ import annotations

import argparse
import collections
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench import cli, graphs, report, server, wire
from bench.loadgen import wait_bounded
from service.engine import Engine


@dataclass
class Options:
    preset: str = "wote"
    transport: str = "msgpack"
    seconds: float = 10.0
    rate_hz: int = 250
    service_env: dict[str, str] = field(default_factory=dict)
    tiny: bool = False
    out: Path = Path("bench/results")
    command: tuple[str, ...] | None = None
    name: str = "profile"


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "profile")
    cli.add_shared(p, "preset")
    p.add_argument("--transport", default="msgpack", help="see bench.wire.TRANSPORTS")
    p.add_argument("--seconds", type=float, default=10.0, help="how long py-spy samples the server")
    cli.add_shared(p, "service_env")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    run(
        Options(
            preset=args.preset,
            transport=args.transport,
            seconds=args.seconds,
            service_env=cli.env_pairs(args.service_env),
            **cli.results(args, command),
        )
    )
    cli.print_markdown(args)


def top_frames(raw: Path, n: int = 25) -> tuple[int, list[tuple[str, int]], list[tuple[str, int]]]:
    """py-spy's raw (collapsed) stacks -> total samples, top frames by self and by inclusive samples."""
    own, incl, total = collections.Counter(), collections.Counter(), 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames, k = stack.split(";"), int(count)
        total += k
        own[frames[-1]] += k
        for f in set(frames):
            incl[f] += k
    return total, own.most_common(n), incl.most_common(n)


def run(opts: Options) -> dict:
    beside = Path(sys.executable).parent / "py-spy"  # the venv's, even when it is not on PATH
    spy = str(beside) if beside.exists() else shutil.which("py-spy")
    if spy is None:
        raise RuntimeError("py-spy is not installed: pip install -e '.[bench]'")
    bm = graphs.prepare(opts.preset, opts.tiny)
    feeds = graphs.feeds(bm, 1)
    outputs = [n for n in Engine(bm.onnx_path, warmup=False).outputs if n not in wire.HIDDEN]
    raw = opts.out / f"{opts.name}.raw.txt"
    opts.out.mkdir(parents=True, exist_ok=True)
    with server.service(bm.root, [opts.preset], opts.out / "logs" / f"{opts.name}.log", opts.service_env) as srv:
        call = wire.TRANSPORTS[opts.transport](srv.url, opts.preset, outputs)
        for _ in range(10):
            call(feeds)
        cmd = [
            spy,
            "record",
            "-p",
            str(srv.proc.pid),
            "-d",
            str(int(opts.seconds) + 1),
            "-r",
            str(opts.rate_hz),
            "-f",
            "raw",
            "-o",
            str(raw),
            "--threads",
            "--nonblocking",
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times, timings, t0 = [], [], time.perf_counter()
        while time.perf_counter() - t0 < opts.seconds and len(times) < 100_000:
            a = time.perf_counter()
            call(feeds)
            times.append(time.perf_counter() - a)
            timings.append(call.last_timing)
        wait_bounded(proc, opts.seconds + 60)
        call.close()
    total, own, incl = top_frames(raw)
    server_ms = {
        k: float(np.median([t[k] for t in timings if k in t]))
        for k in ("queue", "compute", "total")
        if any(k in t for t in timings)
    }
    result = report.header(opts.command) | {
        "preset": opts.preset,
        "transport": opts.transport,
        "requests": len(times),
        "client_median_ms": float(np.median(times) * 1e3),
        "server_ms": server_ms,
        "samples": total,
        "self": own,
        "inclusive": incl,
    }

    def rows(frames: list[tuple[str, int]]) -> list[dict]:
        return [{"frame": f[:140], "samples": k, "share": 100 * k / total} for f, k in frames]

    cols = [("frame", "frame", ""), ("samples", "samples", "d"), ("%", "share", ".1f")]
    md = (
        f"{opts.preset}, sequential B=1 {opts.transport} requests for {opts.seconds:g} s: {len(times)} requests, "
        f"client median {result['client_median_ms']:.2f} ms, server (Server-Timing medians) {server_ms}. "
        f"py-spy at {opts.rate_hz} Hz, all threads, on-CPU samples only (idle waits left out).\n\n"
        f"### By self samples\n\n{report.table(rows(own), cols)}\n\n"
        f"### By inclusive samples\n\n{report.table(rows(incl), cols)}"
    )
    report.write(opts.out, opts.name, result, md)
    return result
