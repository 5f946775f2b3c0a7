"""`plans-bench soak`: N concurrent clients (wrk, closed loop) against plans-serve on loopback for a bounded
time, in slices; throughput, p99 and errors per slice, and the server's RSS (psutil) sampled throughout.
Hostile requests (bench/hostile.py) make up `hostile_share` of all requests in each slice, the warm-up included.
It passes with zero errors on the valid requests, RSS growth (last slice's median over the first's, after a
warm-up at full concurrency) under `max_rss_growth`, and every hostile request answered as it must be."""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil

from bench import cli, graphs, hostile, report, server, wire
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
    hostile_share: float = 0.05  # of all requests in a slice; 0: valid traffic only
    hostile_bomb_bytes: int = 8 << 20  # the msgpack bomb's size (the issue measured 8 MB)
    body_timeout_s: float = 2.0  # PLANS_BODY_TIMEOUT_S for the soak (unless service_env sets it): stalls end soon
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
    p.add_argument(
        "--hostile-share", type=float, default=0.05, help="hostile requests' share of all requests (0: none)"
    )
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
            hostile_share=args.hostile_share,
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


def request_feeds(root: Path, opts: Options) -> tuple[dict[str, np.ndarray], list[str]]:
    """What every client sends: the main graph's own example feeds (contract shapes, zeros), lambda 1; and the
    outputs it asks for."""
    engine = Engine(root / opts.preset / f"{graphs.MAIN_GRAPH[opts.preset]}.onnx", warmup=False)
    feeds = engine.example_feeds(opts.request_batch)
    if "lam" in feeds:
        feeds["lam"] = np.ones_like(feeds["lam"])
    return feeds, [n for n in engine.outputs if n not in wire.HIDDEN]


def service_env(opts: Options) -> dict[str, str]:
    """The settings the soak's server gets on top of the bench's defaults (server.SERVICE_DEFAULTS)."""
    env = {**opts.service_env, "PLANS_MAX_BATCH_SIZE": str(max(opts.max_batch_size, opts.request_batch))}
    if opts.hostile_share > 0:
        env.setdefault("PLANS_BODY_TIMEOUT_S", f"{opts.body_timeout_s:g}")
        for deadline in ("PLANS_IDLE_TIMEOUT_S", "PLANS_SEND_TIMEOUT_S"):  # idle sockets and slow readers end soon
            env.setdefault(deadline, f"{opts.body_timeout_s:g}")
    return env


def run(opts: Options) -> dict:
    if not 0 <= opts.hostile_share < 1:
        raise SystemExit(f"--hostile-share: expected a fraction in [0, 1), got {opts.hostile_share}")
    head = report.header(opts.command)  # now: the machine's load average before the soak, not after it
    root = opts.model_dir or graphs.prepare(opts.preset, opts.tiny).root
    feeds, outputs = request_feeds(root, opts)
    body = wire.BODIES[opts.transport](feeds, outputs)
    path = ROUTES[opts.transport].format(model=opts.preset)
    env = service_env(opts)
    slices = max(1, math.ceil(opts.duration_s / opts.slice_s))
    rows = []
    with server.service(root, [opts.preset], opts.out / "logs" / f"{opts.name}.log", env) as srv:
        settings = {**server.SERVICE_DEFAULTS, **env, "PLANS_GRPC_PORT": srv.env["PLANS_GRPC_PORT"]}  # gRPC kinds
        mix = hostile.Mix(srv.url, feeds, settings, opts.preset, opts.hostile_share, opts.hostile_bomb_bytes)
        with mix:
            run_wrk(srv.url + path, body, opts.connections, opts.warmup_s)  # mix's slice -1
            with RssSampler(srv.proc.pid, opts.rss_every_s) as rss:
                for i in range(slices):
                    t0 = time.monotonic() - rss.start
                    mix.begin(i)
                    r = run_wrk(srv.url + path, body, opts.connections, opts.slice_s)
                    rows.append(slice_row(i, t0, r, rss.rss()))
    result = (
        head
        | {
            "preset": opts.preset,
            "transport": opts.transport,
            "connections": opts.connections,
            "duration_s": opts.duration_s,
            "slice_s": opts.slice_s,
            "request_batch": opts.request_batch,
            "request_bytes": len(body.data),
            "service_env": settings,
            "rows": hostile_columns(rows, mix.records),
            "rss_samples": [[round(t, 2), b] for t, b in rss.samples],
        }
        | summary(rows, rss.samples, opts)
        | hostile_summary(mix, opts)
    )
    result["passed"] = result["passed"] and result["hostile_passed"]
    report.write(opts.out, opts.name, result, markdown(result))
    plot(result, opts.out / f"{opts.name}.png")
    return result


def slice_row(i: int, start_s: float, r: dict, rss_bytes: int) -> dict:
    """One slice's wrk run as a row of the table."""
    return {
        "slice": i,
        "start_s": round(start_s, 2),
        "seconds": r["seconds"],
        "requests": r["requests"],
        "ok": r["ok"],
        "rps": r["rps"],
        "p50_ms": r["latency_ms"]["p50"],
        "p99_ms": r["latency_ms"]["p99"],
        "max_ms": r["latency_ms"]["max"],
        "errors": r["errors"],
        "errors_by_kind": r["errors_by_kind"],
        "rss_mib": rss_bytes / 2**20,
    }


def hostile_columns(rows: list[dict], records: list[hostile.Record]) -> list[dict]:
    """Each slice's hostile requests (by the slice they were sent in), the wrong answers, and their share."""
    for row in rows:
        mine = [r for r in records if r.slice == row["slice"]]
        row["hostile"], row["hostile_bad"] = len(mine), sum(r.bad is not None for r in mine)
        row["hostile_share"] = len(mine) / (len(mine) + row["requests"]) if mine or row["requests"] else 0.0
    return rows


def hostile_summary(mix: hostile.Mix, opts: Options) -> dict:
    """The hostile totals (the warm-up's included), by kind; they pass when every kind was sent and every answer
    was the one it must get."""
    if opts.hostile_share == 0:
        return {"hostile_share_target": 0.0, "hostile_passed": True}
    kinds = hostile.by_kind(mix.kinds, mix.records)
    sliced = [r for r in mix.records if r.slice >= 0]
    bad = sum(k["bad"] for k in kinds)
    return {
        "hostile_share_target": opts.hostile_share,
        "hostile_total": len(mix.records),
        "hostile_in_slices": len(sliced),
        "hostile_bad": bad,
        "hostile_unanswered_at_end": sum(mix.sent.values()) - len(mix.records),
        "hostile_kinds": kinds,
        "hostile_skipped": mix.skipped,
        "hostile_metrics_failures": mix.metrics_failures,
        "hostile_passed": bad == 0 and all(k["sent"] > 0 for k in kinds) and sum(mix.sent.values()) == len(mix.records),
    }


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
        ("hostile", "hostile", "d"),
        ("hostile_bad", "hostile_bad", "d"),
        ("hostile %", "hostile_pct", ".1f"),
        ("RSS MiB", "rss_mib", ".1f"),
    ]
    rows = [r | {"hostile_pct": 100 * r["hostile_share"]} for r in result["rows"]]
    return head + hostile_markdown(result) + "\n\n" + report.table(rows, cols) + hostile_kinds_markdown(result)


def hostile_markdown(result: dict) -> str:
    """The hostile traffic in one paragraph: its share, what was set for it, what was skipped."""
    if not result["hostile_share_target"]:
        return "\n\nNo hostile requests (--hostile-share 0)."
    sliced = sum(r["hostile"] for r in result["rows"])
    share = sliced / (sliced + result["total_requests"]) if sliced else 0.0
    env = result["service_env"]
    skipped = "".join(f" {note}." for note in result["hostile_skipped"])
    lost = result["hostile_unanswered_at_end"]
    return (
        f"\n\nHostile requests: {result['hostile_total']} in all ({result['hostile_in_slices']} in the slices: "
        f"{100 * share:.2f} % of their requests, target {100 * result['hostile_share_target']:g} %; the rest in the "
        f"warm-up), {result['hostile_bad']} answered otherwise than they must be"
        f"{f', {lost} still unanswered at the end' if lost else ''}"
        f". PLANS_BODY_TIMEOUT_S={env.get('PLANS_BODY_TIMEOUT_S', 'default')} for this soak, so that a stalled "
        f"upload ends in seconds.{skipped} Pass: 0 errors on the valid requests, RSS growth under the limit, "
        "every hostile kind sent and every hostile request answered with its status and message."
    )


def hostile_kinds_markdown(result: dict) -> str:
    if not result["hostile_share_target"]:
        return ""
    return "\n\nHostile requests by kind (warm-up included):\n\n" + hostile.markdown(result["hostile_kinds"])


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
