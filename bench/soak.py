"""`plans-bench soak`: N concurrent clients (wrk, closed loop) against plans-serve on loopback for a bounded
time, in slices; throughput, p99 and errors per slice, and the server's RSS (psutil) sampled throughout.
It passes with zero errors and RSS growth (last slice's median over the first's, after a warm-up at full
concurrency) under `max_rss_growth`."""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil

from bench import cli, graphs, report, server, wire
from bench.loadgen import ROUTES, run_wrk
from service.engine import Engine


@dataclass
class Options:
    preset: str = "wote"
    connections: int = 32
    duration_s: float = 300.0
    slice_s: float = 10.0  # one wrk run per slice (whole seconds); RSS is sampled across all of them
    warmup_s: float = 10.0  # a discarded run at full concurrency first: sessions, allocator arenas and caches settle
    rss_every_s: float = 1.0
    max_rss_growth: float = 0.10
    transport: str = "msgpack"
    request_batch: int = 1
    max_batch_size: int = 16
    model_dir: Path | None = None  # exported graphs to serve; None: the bench's own export (graphs.prepare)
    tiny: bool = False
    service_env: dict[str, str] = field(default_factory=dict)
    out: Path = Path("bench/results/soak")
    command: tuple[str, ...] | None = None
    name: str = "soak"


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "soak", out=Options.out)
    cli.add_shared(p, "preset")
    p.add_argument("--connections", type=int, default=32, help="concurrent clients (wrk connections)")
    p.add_argument("--duration", type=float, default=300.0, help="seconds in all")
    p.add_argument("--slice", type=float, default=10.0, help="seconds per wrk run (one row of the table)")
    p.add_argument("--transport", default="msgpack", choices=tuple(ROUTES), help="the request body's wire format")
    cli.add_shared(p, "service_env")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    """Exits 1 when the soak fails (errors, or RSS growth over the limit), after printing its table."""
    result = run(
        Options(
            preset=args.preset,
            connections=args.connections,
            duration_s=args.duration,
            slice_s=args.slice,
            transport=args.transport,
            service_env=cli.env_pairs(args.service_env),
            **cli.results(args, command),
        )
    )
    cli.print_markdown(args)
    if not result["passed"]:
        raise SystemExit(1)


class RssSampler:
    """A thread that records (seconds since start, RSS bytes of a process and its children) every `every_s`."""

    def __init__(self, pid: int, every_s: float) -> None:
        self.process, self.every_s = psutil.Process(pid), every_s
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.start = time.monotonic()

    def rss(self) -> int:
        total = 0
        for p in [self.process, *self.process.children(recursive=True)]:
            try:
                total += p.memory_info().rss
            except psutil.NoSuchProcess:
                pass
        return total

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.monotonic() - self.start, self.rss()))
            self._stop.wait(self.every_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def request_body(root: Path, opts: Options):
    """The request every client sends: the main graph's own example feeds (contract shapes, zeros), lambda 1."""
    engine = Engine(root / opts.preset / f"{graphs.MAIN_GRAPH[opts.preset]}.onnx", warmup=False)
    feeds = engine.example_feeds(opts.request_batch)
    if "lam" in feeds:
        feeds["lam"] = np.ones_like(feeds["lam"])
    return wire.BODIES[opts.transport](feeds, [n for n in engine.outputs if n not in wire.HIDDEN])


def run(opts: Options) -> dict:
    root = opts.model_dir or graphs.prepare(opts.preset, opts.tiny).root
    body = request_body(root, opts)
    path = ROUTES[opts.transport].format(model=opts.preset)
    env = {**opts.service_env, "PLANS_MAX_BATCH_SIZE": str(max(opts.max_batch_size, opts.request_batch))}
    slices = max(1, math.ceil(opts.duration_s / opts.slice_s))
    rows = []
    with server.service(root, [opts.preset], opts.out / "logs" / f"{opts.name}.log", env) as srv:
        run_wrk(srv.url + path, body, opts.connections, opts.warmup_s)
        with RssSampler(srv.proc.pid, opts.rss_every_s) as rss:
            for i in range(slices):
                t0 = time.monotonic() - rss.start
                r = run_wrk(srv.url + path, body, opts.connections, opts.slice_s)
                rows.append(
                    {
                        "slice": i,
                        "start_s": round(t0, 2),
                        "seconds": r["seconds"],
                        "requests": r["requests"],
                        "ok": r["ok"],
                        "rps": r["rps"],
                        "p50_ms": r["latency_ms"]["p50"],
                        "p99_ms": r["latency_ms"]["p99"],
                        "max_ms": r["latency_ms"]["max"],
                        "errors": r["errors"],
                        "errors_by_kind": r["errors_by_kind"],
                        "rss_mib": rss.rss() / 2**20,
                    }
                )
    result = (
        report.header(opts.command)
        | {
            "preset": opts.preset,
            "transport": opts.transport,
            "connections": opts.connections,
            "duration_s": opts.duration_s,
            "slice_s": opts.slice_s,
            "request_batch": opts.request_batch,
            "request_bytes": len(body.data),
            "service_env": {**server.SERVICE_DEFAULTS, **env},
            "rows": rows,
            "rss_samples": [[round(t, 2), b] for t, b in rss.samples],
        }
        | summary(rows, rss.samples, opts)
    )
    report.write(opts.out, opts.name, result, markdown(result))
    plot(result, opts.out / f"{opts.name}.png")
    return result


def summary(rows: list[dict], samples: list[tuple[float, int]], opts: Options) -> dict:
    """Totals, and RSS growth: the median RSS over the last slice against the median over the first."""
    seconds, ok = sum(r["seconds"] for r in rows), sum(r["ok"] for r in rows)
    first_end = rows[1]["start_s"] if len(rows) > 1 else math.inf
    last_start = rows[-1]["start_s"]
    first = [b for t, b in samples if t < first_end] or [samples[0][1]]
    last = [b for t, b in samples if t >= last_start] or [samples[-1][1]]
    growth = float(np.median(last)) / float(np.median(first)) - 1.0
    late = [(t, b) for t, b in samples if t >= samples[-1][0] / 2]  # the second half: a leak keeps a slope there
    slope = float(np.polyfit([t for t, _ in late], [b for _, b in late], 1)[0]) * 60 / 2**20 if len(late) > 2 else 0.0
    errors = sum(r["errors"] for r in rows)
    return {
        "total_requests": sum(r["requests"] for r in rows),
        "errors": errors,
        "rps": ok / seconds if seconds else 0.0,
        "p99_ms_worst_slice": max(r["p99_ms"] for r in rows),
        "p99_ms_median_slice": float(np.median([r["p99_ms"] for r in rows])),
        "rss_mib_first": float(np.median(first)) / 2**20,
        "rss_mib_last": float(np.median(last)) / 2**20,
        "rss_mib_max": max(b for _, b in samples) / 2**20,
        "rss_growth": growth,
        "rss_slope_mib_per_min_second_half": slope,
        "passed": errors == 0 and growth < opts.max_rss_growth,
        "max_rss_growth": opts.max_rss_growth,
    }


def markdown(result: dict) -> str:
    verdict = "PASS" if result["passed"] else "FAIL"
    head = (
        f"{verdict}: {result['connections']} concurrent clients, "
        f"{result['preset']} {result['transport']} B={result['request_batch']} ({result['request_bytes']} bytes), "
        f"{result['duration_s']:g} s in {len(result['rows'])} slices: {result['total_requests']} requests, "
        f"{result['rps']:.1f} req/s, {result['errors']} errors, "
        f"p99 {result['p99_ms_median_slice']:.2f} ms (median slice; worst {result['p99_ms_worst_slice']:.2f} ms), "
        f"server RSS {result['rss_mib_first']:.1f} -> {result['rss_mib_last']:.1f} MiB "
        f"({100 * result['rss_growth']:+.2f} %, limit {100 * result['max_rss_growth']:.0f} %; "
        f"max {result['rss_mib_max']:.1f} MiB; "
        f"{result['rss_slope_mib_per_min_second_half']:+.3f} MiB/min over the second half)."
    )
    cols = [
        ("slice", "slice", "d"),
        ("start s", "start_s", ".1f"),
        ("requests", "requests", "d"),
        ("req/s", "rps", ".1f"),
        ("p50 ms", "p50_ms", ".2f"),
        ("p99 ms", "p99_ms", ".2f"),
        ("max ms", "max_ms", ".2f"),
        ("errors", "errors", "d"),
        ("RSS MiB", "rss_mib", ".1f"),
    ]
    return head + "\n\n" + report.table(result["rows"], cols)


def plot(result: dict, path: Path) -> None:
    """Throughput and p99 per slice, and the server's RSS over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    mid = [r["start_s"] + result["slice_s"] / 2 for r in result["rows"]]
    axes[0].plot(mid, [r["rps"] for r in result["rows"]], "o-")
    axes[1].plot(mid, [r["p99_ms"] for r in result["rows"]], "o-")
    t, rss = zip(*result["rss_samples"], strict=True)
    axes[2].plot(t, np.array(rss) / 2**20)
    for ax, title, ylabel in zip(
        axes, ("throughput", "p99 latency", "server RSS"), ("req/s", "ms", "MiB"), strict=True
    ):
        ax.set_title(f"soak, {result['connections']} clients: {title}")
        ax.set_xlabel("seconds")
        ax.set_ylabel(ylabel)
    axes[2].set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
