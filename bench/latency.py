"""`plans-bench latency`: per preset and batch size, the median and p99 of one call through each path:
torch eager, ONNX Runtime CPU at every optimisation level and in fp16 (in process), and the service end
to end over each wire transport on loopback; each as a ratio to in-process ONNX Runtime ("all")."""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bench import cli, graphs, grpc_load, report, server, wire
from bench.floor import graph_floor
from bench.timing import Budget, summarize, time_calls
from service.engine import OPT_LEVELS, Engine

BASELINE = "ort all"
# a per-call latency has no deadline of its own: as long as the HTTP callers wait (bench.wire), not the 10 s of a load
# run (resworld at B=16 over gRPC took 8.8-9.2 s a call on this machine, and past 10 s the whole run failed)
CALL_TIMEOUT_S = 60.0


@dataclass
class Options:
    presets: tuple[str, ...] = ("wote", "resworld")
    batches: tuple[int, ...] = (1, 4, 16)
    transports: tuple[str, ...] = ("msgpack", "msgpack-fp16", "shm", "shm-copy", "json", "v2", "grpc")
    budget: Budget = field(default_factory=Budget)
    tiny: bool = False
    max_request_mb: float = 700.0  # larger requests are skipped (and say so): memory on a 24 GiB machine
    service_env: dict[str, str] = field(default_factory=dict)
    out: Path = Path("bench/results")
    command: tuple[str, ...] | None = None  # what the result files say reproduces them (default: sys.argv)
    threads: int = 0  # intra-op threads of every ONNX Runtime session, in process and in the service (0: ORT's default)
    name: str = "latency"  # result files: out/<name>.{json,md,png}


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "latency")
    p.add_argument("--presets", type=cli.names, default="wote,resworld", help="presets to measure, comma-separated")
    p.add_argument("--batches", type=cli.ints, default="1,4,16", help="batch sizes, comma-separated")
    p.add_argument(
        "--transports",
        type=cli.names,
        default="msgpack,msgpack-fp16,shm,shm-copy,json,v2,grpc",
        help="service wire formats (see bench.wire.TRANSPORTS; grpc: bench.grpc_load)",
    )
    p.add_argument("--iters", type=int, default=200, help="at most this many timed calls per cell")
    p.add_argument("--seconds", type=float, default=5.0, help="at most this long per cell (at least 3 calls)")
    p.add_argument("--max-request-mb", type=float, default=700.0, help="larger requests are skipped (and say so)")
    cli.add_shared(p, "service_env", "threads")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    run(
        Options(
            presets=args.presets,
            batches=args.batches,
            transports=args.transports,
            budget=Budget(iters=args.iters, seconds=args.seconds),
            max_request_mb=args.max_request_mb,
            service_env=cli.env_pairs(args.service_env),
            threads=args.threads,
            **cli.results(args, command),
        )
    )
    cli.print_markdown(args)


def row(preset: str, batch: int, path: str, times: np.ndarray, flops: float, **extra) -> dict:
    """One table row: stats, per-sample time and achieved GFLOP/s."""
    s = summarize(times)
    return {
        "preset": preset,
        "batch": batch,
        "path": path,
        **s,
        "per_sample_ms": s["median_ms"] / batch,
        "gflops": flops * batch / (s["median_ms"] / 1e3) / 1e9,
        **extra,
    }


def in_process(bm: graphs.BenchModel, opts: Options, flops: float) -> list[dict]:
    """torch eager, ORT at each optimisation level, ORT fp16: every batch size."""
    rows = []
    module = bm.model.graphs[bm.graph].eval()
    engines = {f"ort {lvl}": Engine(bm.onnx_path, optimization=lvl, threads=opts.threads) for lvl in OPT_LEVELS}
    try:
        engines["ort fp16"] = Engine(graphs.fp16_path(bm), optimization="all", threads=opts.threads)
    except Exception as exc:  # an fp16 kernel the CPU provider lacks: report it, keep going
        rows += [
            {
                "preset": bm.cfg.name,
                "batch": b,
                "path": "ort fp16",
                "skipped": f"{type(exc).__name__}: {str(exc)[:160]}",
            }
            for b in opts.batches
        ]
    for batch in opts.batches:
        inputs, feeds = graphs.torch_inputs(bm, batch), graphs.feeds(bm, batch)
        with torch.inference_mode():
            rows.append(
                row(
                    bm.cfg.name,
                    batch,
                    "torch eager",
                    time_calls(functools.partial(module, **inputs), opts.budget),
                    flops,
                )
            )
        for name, engine in engines.items():
            rows.append(
                row(bm.cfg.name, batch, name, time_calls(functools.partial(engine.run, feeds), opts.budget), flops)
            )
    return rows


def through_service(bm: graphs.BenchModel, opts: Options, flops: float, log_dir: Path) -> list[dict]:
    """The service end to end (encode, loopback HTTP, decode) over each transport; outputs checked against ORT."""
    rows = []
    reference = Engine(bm.onnx_path, threads=opts.threads)
    outputs = [n for n in reference.outputs if n not in wire.HIDDEN]
    shm = {"PLANS_SHARED_MEMORY": "true"} if set(opts.transports) & set(wire.SHM_TRANSPORTS) else {}
    env = {**shm, "PLANS_THREADS": str(opts.threads), **opts.service_env}
    with server.service(bm.root, [bm.cfg.name], log_dir / f"service-{bm.cfg.name}.log", env) as srv:
        for batch in opts.batches:
            feeds = graphs.feeds(bm, batch)
            want = reference.run(feeds, outputs)
            mb = sum(a.nbytes for a in feeds.values()) / 2**20
            for transport in opts.transports:
                path = f"service {transport}"
                if mb * (1.4 if transport == "json" else 1.0) > opts.max_request_mb:
                    rows.append(
                        {
                            "preset": bm.cfg.name,
                            "batch": batch,
                            "path": path,
                            "skipped": f"request of {mb:.0f} MiB over --max-request-mb",
                        }
                    )
                    continue
                call = (
                    grpc_load.GrpcCaller(grpc_load.address(srv), bm.cfg.name, outputs, CALL_TIMEOUT_S)
                    if transport == "grpc"
                    else wire.TRANSPORTS[transport](srv.url, bm.cfg.name, outputs)
                )
                got = call(feeds)
                expect = (
                    reference.run(call.seen(feeds), outputs) if hasattr(call, "seen") else want
                )  # fp16: the rounded inputs
                for n in outputs:
                    np.testing.assert_allclose(
                        got[n],
                        expect[n],
                        rtol=getattr(call, "rtol", 1e-4),
                        atol=getattr(call, "atol", 1e-5),
                        err_msg=f"{path} {n}",
                    )
                timings: list[dict[str, float]] = []

                # runs only inside time_calls below, in this same iteration; bound all the same
                def once(call=call, feeds=feeds, timings=timings) -> None:
                    call(feeds)
                    timings.append(call.last_timing)

                times = time_calls(once, opts.budget)
                call.close()
                server_ms = {
                    k: float(np.median([t[k] for t in timings if k in t]))
                    for k in ("queue", "compute", "total")
                    if any(k in t for t in timings)
                }
                rows.append(row(bm.cfg.name, batch, path, times, flops, request_mib=mb, server_ms=server_ms or None))
    return rows


def add_ratios(rows: list[dict]) -> None:
    """ratio = median / median of in-process ORT ("all") at the same preset and batch."""
    base = {(r["preset"], r["batch"]): r["median_ms"] for r in rows if r["path"] == BASELINE}
    for r in rows:
        if "median_ms" in r:
            r["ratio_to_ort"] = r["median_ms"] / base[(r["preset"], r["batch"])]


def run(opts: Options) -> dict:
    """Every preset, every batch, every path; returns the result dict (also written to opts.out)."""
    result = report.header(opts.command) | {
        "budget": vars(opts.budget),
        "service_env": {**server.SERVICE_DEFAULTS, **opts.service_env},
    }
    rows, floors = [], {}
    for preset in opts.presets:
        bm = graphs.prepare(preset, opts.tiny)
        floor = graph_floor(bm.onnx_path, graphs.feeds(bm, 1))
        floors[preset] = floor | {"graph": bm.graph, "weights": bm.weights}
        rows += in_process(bm, opts, floor["flops_per_sample"])
        rows += through_service(bm, opts, floor["flops_per_sample"], opts.out / "logs")
    add_ratios(rows)
    result |= {"floor": floors, "rows": rows}
    report.write(opts.out, opts.name, result, markdown(result))
    plot(result, opts.out / f"{opts.name}.png")
    return result


def markdown(result: dict) -> str:
    cols = [
        ("preset", "preset", ""),
        ("B", "batch", "d"),
        ("path", "path", ""),
        ("median ms", "median_ms", ".3f"),
        ("p99 ms", "p99_ms", ".3f"),
        ("x ORT", "ratio_to_ort", ".2f"),
        ("ms/sample", "per_sample_ms", ".3f"),
        ("GFLOP/s", "gflops", ".1f"),
        ("n", "n", "d"),
    ]
    floor_rows = [
        {
            "preset": p,
            **f,
            "mflops": f["flops_per_sample"] / 1e6,
            "in_mib": f["input_bytes_per_sample"] / 2**20,
            "out_mib": f["output_bytes_per_sample"] / 2**20,
            "w_mib": f["weight_bytes"] / 2**20,
        }
        for p, f in result["floor"].items()
    ]
    floor_cols = [
        ("preset", "preset", ""),
        ("graph", "graph", ""),
        ("MFLOP/sample", "mflops", ".1f"),
        ("input MiB/sample", "in_mib", ".3f"),
        ("output MiB/sample", "out_mib", ".3f"),
        ("weights MiB", "w_mib", ".3f"),
        ("weights", "weights", ""),
    ]
    skipped = [
        f"- {r['preset']} B={r['batch']} {r['path']}: skipped ({r['skipped']})"
        for r in result["rows"]
        if "skipped" in r
    ]
    return "\n\n".join(
        [
            "## Floor",
            report.table(floor_rows, floor_cols),
            "## Latency",
            report.table([r for r in result["rows"] if "median_ms" in r], cols),
            "\n".join(skipped),
        ]
    )


def plot(result: dict, path: Path) -> None:
    """Median per path, grouped by batch, one panel per preset (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(result["floor"])
    fig, axes = plt.subplots(1, len(presets), figsize=(7 * len(presets), 4.5), squeeze=False)
    for ax, preset in zip(axes[0], presets, strict=True):
        rows = [r for r in result["rows"] if r["preset"] == preset and "median_ms" in r]
        paths = list(dict.fromkeys(r["path"] for r in rows))
        batches = sorted({r["batch"] for r in rows})
        width = 0.8 / len(paths)
        for i, p in enumerate(paths):
            ys = [next((r["median_ms"] for r in rows if r["path"] == p and r["batch"] == b), np.nan) for b in batches]
            ax.bar(np.arange(len(batches)) + i * width, ys, width, label=p)
        ax.set_xticks(np.arange(len(batches)) + 0.4 - width / 2, [f"B={b}" for b in batches])
        ax.set_yscale("log")
        ax.set_ylabel("median latency per call (ms)")
        ax.set_title(f"{preset}: latency by path")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
