"""`plans-bench perf`: NVIDIA's perf_analyzer against plans-serve over HTTP, gRPC and system shared memory, beside
wrk sending the same V2 bytes over HTTP at the same concurrency (`bench.perf_analyzer` drives the binary).

Before each preset's server starts, in-process ONNX Runtime at B=16 is timed alone (`bench.load.ort_throughput`),
the reference of the saturated goals; each measurement records the server's CPU seconds and the requests it
answered (the success count of Triton's statistics, every worker's), so CPU per request is exact.

One server per preset (shared memory on, perf_analyzer's region keys let in), then per transport one perf_analyzer
measurement at each concurrency, then wrk with the V2 binary body of the same arrays asking for every output (as
perf_analyzer does) for as long as perf_analyzer's three windows. `--write-data DIR` only writes the `--input-data`
files (`<preset>.json`: the arrays `plans-bench load` sends; `<preset>.all.json`: every input, which perf_analyzer's
shared memory needs) and exits.
"""

from __future__ import annotations

import argparse
import json
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench import cli, graphs, grpc_load, report, server, wire
from bench import perf_analyzer as pa
from bench.load import ort_throughput
from bench.loadgen import ROUTES, run_wrk
from bench.timing import Budget
from model.contract import SOURCE_GRAPHS, STYLE_GRAPH
from model.examples import example_inputs
from service.engine import Engine

TRANSPORTS = tuple(pa.PROTOCOLS)


@dataclass
class Options:
    presets: tuple[str, ...] = ("wote", "resworld")
    concurrency: tuple[int, ...] = (16,)
    transports: tuple[str, ...] = TRANSPORTS
    window_ms: int = 5000
    compare: bool = True  # wrk with the same V2 bytes beside each concurrency
    write_data: Path | None = None
    service_env: dict[str, str] = field(default_factory=dict)
    tiny: bool = False
    out: Path = Path("bench/results")
    command: tuple[str, ...] | None = None
    name: str = "perf"
    ort_batch: int = 16  # the in-process reference of the saturated goals
    budget: Budget = field(default_factory=Budget)


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "perf")
    p.add_argument("--presets", type=cli.names, default="wote,resworld", help="presets, comma-separated")
    p.add_argument("--concurrency", type=cli.ints, default="16", help="concurrent requests, comma-separated")
    p.add_argument("--transports", type=cli.names, default=",".join(TRANSPORTS), help="of " + ", ".join(TRANSPORTS))
    p.add_argument("--window-ms", type=int, default=5000, help="perf_analyzer's measurement window")
    p.add_argument("--no-compare", action="store_true", help="no wrk run beside perf_analyzer's")
    p.add_argument("--write-data", type=Path, help="only write the --input-data files into this folder")
    cli.add_shared(p, "service_env")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    unknown = set(args.transports) - set(TRANSPORTS)
    if unknown:
        raise SystemExit(f"--transports: {', '.join(sorted(unknown))}; expected some of {', '.join(TRANSPORTS)}")
    opts = Options(
        presets=args.presets,
        concurrency=args.concurrency,
        transports=args.transports,
        window_ms=args.window_ms,
        compare=not args.no_compare,
        write_data=args.write_data,
        service_env=cli.env_pairs(args.service_env),
        **cli.results(args, command),
    )
    if opts.write_data is not None:
        for path in write_data(opts.write_data, opts.presets, opts.tiny):
            print(path)
        return
    run(opts)
    cli.print_markdown(args)


def arrays(bm: graphs.BenchModel, every_input: bool) -> dict[str, np.ndarray]:
    """The wire inputs of one B=1 request: those `plans-bench load` sends (its main graph's), or every input of
    every graph of the preset (the main graph's values kept)."""
    inputs, _ = wire.split_feeds(graphs.feeds(bm, 1))
    if every_input:
        for graph in (STYLE_GRAPH, *SOURCE_GRAPHS[bm.cfg.name].values()):
            extra = {k: v.numpy() for k, v in example_inputs(bm.cfg, graph, batch=1).items() if v is not None}
            inputs = wire.split_feeds(extra)[0] | inputs
    return inputs


def data_files(folder: Path, bm: graphs.BenchModel) -> dict[bool, Path]:
    """every_input -> the preset's --input-data file, written."""
    name = bm.cfg.name
    return {
        every: pa.write_input_data(folder / f"{name}{'.all' if every else ''}.json", arrays(bm, every))
        for every in (False, True)
    }


def write_data(folder: Path, presets: tuple[str, ...], tiny: bool) -> list[Path]:
    return [path for preset in presets for path in data_files(folder, graphs.prepare(preset, tiny)).values()]


def served(srv: server.Server, model: str) -> int:
    """Requests the server has answered with success for `model`, every worker's (Triton's statistics)."""
    with urllib.request.urlopen(f"{srv.url}/v2/models/{model}/stats", timeout=10) as answer:
        return int(json.load(answer)["model_stats"][0]["inference_stats"]["success"]["count"])


def measure(
    srv: server.Server, model: str, cmd: list[str], env: dict[str, str], csv_path: Path, limit_s: float
) -> dict:
    cpu, before = srv.cpu_seconds(), served(srv, model)
    result = pa.run(cmd, env, csv_path, limit_s)
    return result | per_request(srv.cpu_seconds() - cpu, served(srv, model) - before)


def per_request(cpu_s: float, requests: int) -> dict:
    """The server's CPU over a measurement, the requests it answered in it, and their quotient in ms."""
    return {"server_cpu_s": cpu_s, "requests": requests, "server_cpu_ms": 1e3 * cpu_s / requests if requests else None}


def run(opts: Options) -> dict:
    exe, env = pa.binary()
    logs = opts.out / "logs"
    result = report.header(opts.command) | {"window_ms": opts.window_ms, "rows": [], "ort_in_process": {}}
    limit_s = 5 * opts.window_ms / 1e3 + 60  # five windows, start-up and the config's fetch
    for preset in opts.presets:
        bm = graphs.prepare(preset, opts.tiny)
        files = data_files(logs / "perf-data", bm)
        result["ort_in_process"][preset] = ort_throughput(bm, opts.ort_batch, opts.budget)  # before the server
        service_env = {"PLANS_SHARED_MEMORY": "true", "PLANS_SHM_KEY_PREFIX": pa.SHM_KEY_PREFIX, **opts.service_env}
        with server.service(bm.root, [preset], logs / f"perf-{preset}.log", service_env) as srv:
            targets = {"http": f"{server.HOST}:{srv.port}", "grpc": grpc_load.address(srv)}
            for n in opts.concurrency:
                for transport in opts.transports:
                    csv_path = logs / f"perf-{preset}-{transport}-{n}.csv"
                    data = files[transport.endswith("-shm")]  # perf_analyzer's shared memory wants every input
                    target = targets[pa.PROTOCOLS[transport]]
                    cmd = pa.command(exe, target, preset, transport, data, n, opts.window_ms, csv_path)
                    row = measure(srv, preset, cmd, env, csv_path, limit_s)
                    result["rows"].append(
                        {"preset": preset, "client": "perf_analyzer", "transport": transport, "concurrency": float(n)}
                        | row
                    )
                if opts.compare:
                    result["rows"].append(
                        {"preset": preset, "client": "wrk", "transport": "http"} | wrk(srv, bm, n, opts)
                    )
    result["ratios"] = ratios(result["rows"], result["ort_in_process"])
    report.write(opts.out, opts.name, result, markdown(result))
    return result


def wrk(srv: server.Server, bm: graphs.BenchModel, connections: int, opts: Options) -> dict:
    """wrk with the V2 binary body of the same arrays, asking for every output, for three windows."""
    outputs = list(Engine(bm.onnx_path, warmup=False).outputs)  # every output, hidden ones too: perf_analyzer's ask
    body = wire.v2_body(arrays(bm, every_input=False), outputs)  # no lambda parameter, as perf_analyzer sends
    cpu, before = srv.cpu_seconds(), served(srv, bm.cfg.name)
    r = run_wrk(srv.url + ROUTES["v2"].format(model=bm.cfg.name), body, connections, 3 * opts.window_ms / 1e3)
    lat = r["latency_ms"]
    return {
        "concurrency": float(connections),
        "infer_per_s": r["samples_per_s"],
        "p50_ms": lat["p50"],
        "p99_ms": lat["p99"],
        "errors": r["errors"],
        "client_cpu_s": r["client_cpu_s"],
        **per_request(srv.cpu_seconds() - cpu, served(srv, bm.cfg.name) - before),
        "returncode": 0,
    }


def ratios(rows: list[dict], ort: dict[str, dict] | None = None) -> list[dict]:
    """Per preset and concurrency: perf_analyzer's HTTP and gRPC throughput over wrk's, gRPC over HTTP, and
    HTTP with system shared memory over in-process ORT's samples/s (`ort`: preset -> ort_throughput)."""
    out, ort = [], ort or {}
    by = {(r["preset"], r["concurrency"], r["client"], r["transport"]): r.get("infer_per_s") for r in rows}
    for preset, n in dict.fromkeys((r["preset"], r["concurrency"]) for r in rows):
        wrk_rps, http, grpc, shm = (
            by.get((preset, n, c, t))
            for c, t in (
                ("wrk", "http"),
                ("perf_analyzer", "http"),
                ("perf_analyzer", "grpc"),
                ("perf_analyzer", "http-shm"),
            )
        )
        out.append(
            {
                "preset": preset,
                "concurrency": n,
                "perf_http_over_wrk": http / wrk_rps if http and wrk_rps else None,
                "perf_grpc_over_wrk": grpc / wrk_rps if grpc and wrk_rps else None,
                "perf_grpc_over_perf_http": grpc / http if grpc and http else None,
                "perf_http_shm_over_ort": shm / ort[preset]["samples_per_s"] if shm and preset in ort else None,
            }
        )
    return out


def markdown(result: dict) -> str:
    cols = [
        ("preset", "preset", ""),
        ("client", "client", ""),
        ("transport", "transport", ""),
        ("conc", "concurrency", ".0f"),
        ("exit", "returncode", "d"),
        ("req/s", "infer_per_s", ".1f"),
        ("p50 ms", "p50_ms", ".2f"),
        ("p99 ms", "p99_ms", ".2f"),
        ("server queue ms", "server_queue_ms", ".2f"),
        ("server infer ms", "server_compute_infer_ms", ".2f"),
        ("client CPU s", "client_cpu_s", ".2f"),
        ("server CPU s", "server_cpu_s", ".2f"),
        ("requests", "requests", "d"),
        ("server CPU ms/request", "server_cpu_ms", ".2f"),
    ]
    ratio_cols = [
        ("preset", "preset", ""),
        ("conc", "concurrency", ".0f"),
        ("perf HTTP / wrk V2", "perf_http_over_wrk", ".2f"),
        ("perf gRPC / wrk V2", "perf_grpc_over_wrk", ".2f"),
        ("perf gRPC / perf HTTP", "perf_grpc_over_perf_http", ".2f"),
        ("perf HTTP-shm / in-process ORT", "perf_http_shm_over_ort", ".2f"),
    ]
    head = (
        f"perf_analyzer (B=1, closed loop, {result['window_ms']} ms windows) and wrk (the same V2 bytes over HTTP, "
        "three windows long) against plans-serve; `-shm`: inputs and outputs in system shared memory. "
        "In-process ORT (timed alone, before the server): "
        + ", ".join(
            f"{p} B={o['batch']} {o['samples_per_s']:.0f} samples/s" for p, o in result["ort_in_process"].items()
        )
        + "."
    )
    return head + "\n\n" + report.table(result["rows"], cols) + "\n\n" + report.table(result["ratios"], ratio_cols)
