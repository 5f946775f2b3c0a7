"""`plans-bench load`: the service under wrk on loopback, micro-batching on and off, closed loop (N
concurrent connections) and open loop (a fixed arrival rate), each for a bounded time; against the
in-process ONNX Runtime throughput of the same graph."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from bench import cli, graphs, grpc_load, report, server, wire
from bench.loadgen import ROUTES, Body, run_wrk
from bench.timing import Budget, summarize, time_calls
from service.engine import Engine

OPEN_CONNECTIONS = 64  # enough outstanding requests that arrivals rarely wait for a free connection


@dataclass
class Options:
    preset: str = "wote"
    concurrency: tuple[int, ...] = (1, 4, 16, 64)
    rate_fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 0.9)  # open-loop rates, of the closed-loop peak (batching on)
    rates: tuple[float, ...] = ()  # explicit open-loop rates (req/s), instead of the fractions
    duration_s: float = 10.0
    warmup_s: float = 1.0  # a discarded wrk run before each server's measurements (0: none)
    transport: str = "msgpack"
    grpc_concurrency: tuple[int, ...] = ()  # closed-loop gRPC runs of the same arrays (bench.grpc_load), channels each
    request_batch: int = 1
    batching: dict[str, int] = field(default_factory=lambda: {"on": 16, "off": 1})  # mode -> PLANS_MAX_BATCH_SIZE
    ort_batch: int = 16
    budget: Budget = field(default_factory=Budget)
    service_env: dict[str, str] = field(default_factory=dict)
    tiny: bool = False
    out: Path = Path("bench/results")
    command: tuple[str, ...] | None = None
    name: str = "load"  # result files: out/<name>.{json,md,png}


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "load")
    cli.add_shared(p, "preset")
    p.add_argument("--concurrency", type=cli.ints, default="1,4,16,64", help="closed-loop connections, comma-separated")
    p.add_argument(
        "--rate-fractions",
        type=cli.floats,
        default="0.25,0.5,0.75,0.9",
        help="open-loop rates, of the closed-loop peak",
    )
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    p.add_argument("--transport", default="msgpack", choices=tuple(ROUTES), help="the request body's wire format")
    p.add_argument(
        "--grpc-concurrency",
        type=lambda s: cli.ints(s) if s else (),
        default="",
        help="closed-loop gRPC runs (bench.grpc_load), channels each, comma-separated; empty: none",
    )
    p.add_argument("--max-batch-size", type=int, default=16, help="PLANS_MAX_BATCH_SIZE with batching on (off is 1)")
    cli.add_shared(p, "service_env")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    run(
        Options(
            preset=args.preset,
            concurrency=args.concurrency,
            rate_fractions=args.rate_fractions,
            duration_s=args.duration,
            transport=args.transport,
            batching={"on": args.max_batch_size, "off": 1},
            grpc_concurrency=args.grpc_concurrency,
            service_env=cli.env_pairs(args.service_env),
            **cli.results(args, command),
        )
    )
    cli.print_markdown(args)


def ort_throughput(bm: graphs.BenchModel, batch: int, budget: Budget) -> dict:
    """In-process ONNX Runtime samples/s at `batch` (median call)."""
    engine, feeds = Engine(bm.onnx_path), graphs.feeds(bm, batch)
    s = summarize(time_calls(lambda: engine.run(feeds), budget))
    return {"batch": batch, **s, "samples_per_s": batch / (s["median_ms"] / 1e3)}


def measure(srv: server.Server, url: str, body: Body, connections: int, duration_s: float, rate: float = 0.0) -> dict:
    """One wrk run with the server's CPU seconds over it."""
    cpu0 = srv.cpu_seconds()
    r = run_wrk(url, body, connections, duration_s, rate)
    return r | {"server_cpu_s": srv.cpu_seconds() - cpu0}


def flat(mode: str, loop: str, connections: int, rate: float | None, r: dict, ort_sps: float) -> dict:
    lat = r["latency_ms"]
    return {
        "mode": mode,
        "loop": loop,
        "connections": connections,
        "offered_rps": rate,
        "rps": r["rps"],
        "samples_per_s": r["samples_per_s"],
        "p50_ms": lat["p50"],
        "p95_ms": lat["p95"],
        "p99_ms": lat["p99"],
        "errors": r["errors"],
        "late": r["late"],
        "requests": r["requests"],
        "client_cpu_s": r["client_cpu_s"],
        "server_cpu_s": r["server_cpu_s"],
        "ratio_to_ort": r["samples_per_s"] / ort_sps,
    }


def run(opts: Options) -> dict:
    bm = graphs.prepare(opts.preset, opts.tiny)
    outputs = [n for n in Engine(bm.onnx_path, warmup=False).outputs if n not in wire.HIDDEN]
    body = wire.BODIES[opts.transport](graphs.feeds(bm, opts.request_batch), outputs)
    url_path = ROUTES[opts.transport].format(model=opts.preset)
    ort = ort_throughput(bm, opts.ort_batch, opts.budget)
    result = report.header(opts.command) | {
        "preset": opts.preset,
        "transport": opts.transport,
        "request_batch": opts.request_batch,
        "request_bytes": len(body.data),
        "duration_s": opts.duration_s,
        "weights": bm.weights,
        "ort_in_process": ort,
        "batching": opts.batching,
        "service_env": {**server.SERVICE_DEFAULTS, **opts.service_env},
    }
    rows: list[dict] = []
    rates: list[float] = list(opts.rates)
    message = grpc_load.request_message(opts.preset, graphs.feeds(bm, opts.request_batch), outputs)
    per_mode = len(opts.concurrency) + len(opts.rates or opts.rate_fractions) + len(opts.grpc_concurrency)
    total = len(opts.batching) * per_mode
    with tqdm(total=total, desc="load", unit="run") as bar:
        for mode, max_batch in opts.batching.items():
            env = {**opts.service_env, "PLANS_MAX_BATCH_SIZE": str(max(max_batch, opts.request_batch))}
            with server.service(bm.root, [opts.preset], opts.out / "logs" / f"load-{mode}.log", env) as srv:
                url = srv.url + url_path
                if opts.warmup_s > 0:
                    run_wrk(url, body, 4, opts.warmup_s)  # warm-up, discarded
                for n in opts.concurrency:
                    bar.set_postfix_str(f"batching {mode}, closed loop, {n} connections")
                    rows.append(
                        flat(mode, "closed", n, None, measure(srv, url, body, n, opts.duration_s), ort["samples_per_s"])
                    )
                    bar.update()
                if not rates:  # the same offered rates for every mode: fractions of the first mode's closed-loop peak
                    peak = max(r["rps"] for r in rows)
                    rates = [round(f * peak, 1) for f in opts.rate_fractions]
                for rate in rates:
                    bar.set_postfix_str(f"batching {mode}, open loop, {rate:g} req/s")
                    rows.append(
                        flat(
                            mode,
                            "open",
                            OPEN_CONNECTIONS,
                            rate,
                            measure(srv, url, body, OPEN_CONNECTIONS, opts.duration_s, rate),
                            ort["samples_per_s"],
                        )
                    )
                    bar.update()
                for n in opts.grpc_concurrency:
                    bar.set_postfix_str(f"batching {mode}, gRPC closed loop, {n} channels")
                    measured = grpc_load.measure(srv, message, opts.request_batch, n, opts.duration_s)
                    rows.append(flat(mode, "closed grpc", n, None, measured, ort["samples_per_s"]))
                    bar.update()
    result["rows"] = rows
    report.write(opts.out, opts.name, result, markdown(result))
    plot(result, opts.out / f"{opts.name}.png")
    return result


def markdown(result: dict) -> str:
    ort = result["ort_in_process"]
    cols = [
        ("batching", "mode", ""),
        ("loop", "loop", ""),
        ("conns", "connections", "d"),
        ("offered req/s", "offered_rps", ".1f"),
        ("req/s", "rps", ".1f"),
        ("samples/s", "samples_per_s", ".1f"),
        (f"x ORT B={ort['batch']}", "ratio_to_ort", ".2f"),
        ("p50 ms", "p50_ms", ".2f"),
        ("p95 ms", "p95_ms", ".2f"),
        ("p99 ms", "p99_ms", ".2f"),
        ("errors", "errors", "d"),
        ("late", "late", "d"),
        ("client CPU s", "client_cpu_s", ".2f"),
        ("server CPU s", "server_cpu_s", ".2f"),
    ]
    head = (
        f"{result['preset']}, {result['transport']} requests of B={result['request_batch']} "
        f"({result['request_bytes'] / 2**20:.2f} MiB), {result['duration_s']:g} s per run; "
        f"in-process ONNX Runtime at B={ort['batch']}: {ort['samples_per_s']:.1f} samples/s "
        f"(median {ort['median_ms']:.2f} ms). `late`: open-loop arrivals that found every connection busy."
    )
    return head + "\n\n" + report.table(result["rows"], cols)


def plot(result: dict, path: Path) -> None:
    """Throughput and p99 against concurrency (closed loop) and against offered rate (open loop)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    ort = result["ort_in_process"]["samples_per_s"]
    for mode in result["batching"]:
        closed = [r for r in result["rows"] if r["mode"] == mode and r["loop"] == "closed"]
        opened = [r for r in result["rows"] if r["mode"] == mode and r["loop"] == "open"]
        n = [r["connections"] for r in closed]
        axes[0].plot(n, [r["samples_per_s"] for r in closed], "o-", label=f"batching {mode}")
        axes[1].plot(n, [r["p99_ms"] for r in closed], "o-", label=f"batching {mode}")
        axes[2].plot([r["offered_rps"] for r in opened], [r["p99_ms"] for r in opened], "o-", label=f"batching {mode}")
    axes[0].axhline(ort, color="k", ls="--", label=f"in-process ORT B={result['ort_in_process']['batch']}")
    for ax, title, ylabel in zip(
        axes,
        ("closed loop: throughput", "closed loop: p99", "open loop: p99"),
        ("samples/s", "p99 ms", "p99 ms"),
        strict=True,
    ):
        ax.set_title(f"{result['preset']} {title}")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
    for ax in axes[:2]:
        ax.set_xscale("log", base=2)
        ax.set_xlabel("concurrent connections")
    for ax in axes:
        ax.set_yscale("log")
    axes[2].set_xlabel("offered requests/s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
