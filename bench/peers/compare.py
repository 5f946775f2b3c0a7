"""`plans-bench peers`: the same ONNX graph, inputs and load generator (wrk) against this service,
KServe's Python model server and Triton through PyTriton (V2 binary: the same body bytes as ours) and
LitServe (the v1 JSON body: the same bytes as ours), each started in turn on a loopback port with its own
batching on and the same ONNX Runtime thread settings as ours."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench import cli, graphs, report, server, wire
from bench.loadgen import ROUTES, run_wrk
from bench.peers import PEERS, Peer, ensure_venv
from service.engine import Engine

OURS = "plans"
OUR_PROTOCOLS = ("msgpack", "v2", "json")  # msgpack: our own; v2: KServe's bytes; json: LitServe's bytes


@dataclass
class Options:
    preset: str = "wote"
    peers: tuple[str, ...] = ("kserve", "litserve", "triton")
    our_protocols: tuple[str, ...] = OUR_PROTOCOLS
    concurrency: tuple[int, ...] = (1, 16, 64)
    duration_s: float = 10.0
    warmup_s: float = 1.0  # a discarded wrk run before each server's measurements (0: none)
    max_batch_size: int = 16
    batch_timeout_ms: float = 2.0  # LitServe's batch_timeout, Triton's queue delay (KServe's server has no batcher)
    threads: int = 0  # intra-op threads of every ONNX Runtime session, ours and the peers' (0: ORT's default)
    tiny: bool = False
    out: Path = Path("bench/results")
    command: tuple[str, ...] | None = None
    name: str = "peers"  # result files: out/<name>.{json,md,png}


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "peers")
    cli.add_shared(p, "preset")
    p.add_argument("--peers", type=cli.names, default=",".join(Options.peers), help=f"of {', '.join(PEERS)}")
    p.add_argument("--concurrency", type=cli.ints, default="1,16,64", help="wrk connections, comma-separated")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    p.add_argument("--max-batch-size", type=int, default=16, help="every batching server's largest batch")
    p.add_argument("--batch-timeout-ms", type=float, default=2.0, help="LitServe's batch_timeout, Triton's queue delay")
    cli.add_shared(p, "threads")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    run(
        Options(
            preset=args.preset,
            peers=args.peers,
            concurrency=args.concurrency,
            duration_s=args.duration,
            max_batch_size=args.max_batch_size,
            batch_timeout_ms=args.batch_timeout_ms,
            threads=args.threads,
            **cli.results(args, command),
        )
    )
    cli.print_markdown(args)


def check_answer(
    url: str,
    protocol: str,
    model: str,
    feeds: dict[str, np.ndarray],
    outputs: list[str],
    want: dict[str, np.ndarray],
    path: str | None = None,
    column_scalars: bool = False,
) -> None:
    """One request through the server must give in-process ONNX Runtime's outputs (`column_scalars`: a
    per-sample scalar may come back as (B, 1), as Triton's API shapes it)."""
    if protocol == "v2":
        call = wire.V2Caller(url, model, outputs)
    else:
        call = wire.TRANSPORTS[protocol](url, model, outputs)
        call.path = path or call.path
    got = call(feeds)
    call.close()
    for n in outputs:
        have = got[n]
        if column_scalars and want[n].ndim == 1:
            assert have.shape == (*want[n].shape, 1), f"{url} {n}: shape {have.shape}, want {want[n].shape} + (1,)"
            have = have[:, 0]
        np.testing.assert_allclose(have, want[n], rtol=1e-4, atol=1e-5, err_msg=f"{url} {n}")


def load_rows(name: str, protocol: str, srv: server.Server, url: str, body, opts: Options, bar: tqdm) -> list[dict]:
    """wrk at each concurrency against one server."""
    rows = []
    if opts.warmup_s > 0:
        run_wrk(url, body, 4, opts.warmup_s)  # warm-up, discarded
    for n in opts.concurrency:
        bar.set_postfix_str(f"{name} {protocol}, {n} connections")
        cpu0 = srv.cpu_seconds()
        r = run_wrk(url, body, n, opts.duration_s)
        lat = r["latency_ms"]
        rows.append(
            {
                "server": name,
                "protocol": protocol,
                "connections": n,
                "rps": r["rps"],
                "samples_per_s": r["samples_per_s"],
                "p50_ms": lat["p50"],
                "p99_ms": lat["p99"],
                "errors": r["errors"],
                "requests": r["requests"],
                "client_cpu_s": r["client_cpu_s"],
                "server_cpu_s": srv.cpu_seconds() - cpu0,
            }
        )
        bar.update()
    return rows


def add_ratios(rows: list[dict]) -> None:
    """Each row against ours at the same concurrency: over the same protocol (same bytes), and over our
    fastest protocol (same tensors): our req/s over its req/s, its p99 over our p99."""
    ours = [r for r in rows if r["server"] == OURS]
    for r in rows:
        same = next(o for o in ours if (o["protocol"], o["connections"]) == (r["protocol"], r["connections"]))
        best = max((o for o in ours if o["connections"] == r["connections"]), key=lambda o: o["rps"])
        r["ours_throughput_x"] = same["rps"] / r["rps"] if r["rps"] else float("inf")
        r["p99_vs_ours_x"] = r["p99_ms"] / same["p99_ms"]
        r["ours_best"] = best["protocol"]
        r["ours_best_throughput_x"] = best["rps"] / r["rps"] if r["rps"] else float("inf")
        r["p99_vs_ours_best_x"] = r["p99_ms"] / best["p99_ms"]


def run(opts: Options) -> dict:
    bm = graphs.prepare(opts.preset, opts.tiny)
    reference = Engine(bm.onnx_path, threads=opts.threads)
    outputs = [n for n in reference.outputs if n not in wire.HIDDEN]
    feeds = graphs.feeds(bm, 1)
    want = reference.run(feeds, outputs)
    peers: list[Peer] = [PEERS[p] for p in opts.peers]
    for p in peers:
        ensure_venv(p)
    protocols = list(
        dict.fromkeys([*opts.our_protocols, *(p.protocol for p in peers)])
    )  # ours over every peer's protocol
    bodies = {protocol: wire.BODIES[protocol](feeds, outputs) for protocol in protocols}
    env = {"PLANS_MAX_BATCH_SIZE": str(opts.max_batch_size), "PLANS_THREADS": str(opts.threads)}  # queue delay: ours
    rows: list[dict] = []
    total = len(opts.concurrency) * (len(protocols) + len(peers))
    with tqdm(total=total, desc="peers", unit="run") as bar:
        with server.service(bm.root, [opts.preset], opts.out / "logs" / "peers-plans.log", env) as srv:
            for protocol in protocols:
                url = srv.url + ROUTES[protocol].format(model=opts.preset)
                check_answer(srv.url, protocol, opts.preset, feeds, outputs, want)
                rows += load_rows(OURS, protocol, srv, url, bodies[protocol], opts, bar)
        for p in peers:
            port = server.free_port()
            cmd = p.command(bm.onnx_path, opts.preset, port, opts.max_batch_size, opts.batch_timeout_ms, opts.threads)
            with server.Server(cmd, port, p.ready_path(opts.preset), opts.out / "logs" / f"peers-{p.name}.log") as srv:
                url = srv.url + p.infer_path(opts.preset)
                check_answer(
                    srv.url, p.protocol, opts.preset, feeds, outputs, want, p.infer_path(opts.preset), p.column_scalars
                )
                rows += load_rows(p.name, p.protocol, srv, url, bodies[p.protocol], opts, bar)
    add_ratios(rows)
    result = report.header(opts.command) | {
        "preset": opts.preset,
        "weights": bm.weights,
        "duration_s": opts.duration_s,
        "max_batch_size": opts.max_batch_size,
        "batch_timeout_ms": opts.batch_timeout_ms,
        "threads": opts.threads,
        "request_bytes": {k: len(b.data) for k, b in bodies.items()},
        "rows": rows,
        "peer_versions": {p.name: requirement_version(p) for p in peers},
    }
    report.write(opts.out, opts.name, result, markdown(result))
    plot(result, opts.out / f"{opts.name}.png")
    return result


def requirement_version(peer: Peer) -> str:
    """The pinned version of the peer's own package."""
    for line in peer.requirements.read_text().splitlines():
        if line.lower().startswith(f"{peer.package or peer.name}=="):
            return line.split("==", 1)[1]
    return "?"


def markdown(result: dict) -> str:
    cols = [
        ("server", "server", ""),
        ("protocol", "protocol", ""),
        ("conns", "connections", "d"),
        ("req/s", "rps", ".1f"),
        ("p50 ms", "p50_ms", ".2f"),
        ("p99 ms", "p99_ms", ".2f"),
        ("ours / its req/s", "ours_throughput_x", ".2f"),
        ("its p99 / ours", "p99_vs_ours_x", ".2f"),
        ("ours best", "ours_best", ""),
        ("ours best / its req/s", "ours_best_throughput_x", ".2f"),
        ("its p99 / ours best", "p99_vs_ours_best_x", ".2f"),
        ("errors", "errors", "d"),
        ("client CPU s", "client_cpu_s", ".2f"),
        ("server CPU s", "server_cpu_s", ".2f"),
    ]
    head = (
        f"{result['preset']}, B=1 requests, {result['duration_s']:g} s per run, batching on where the server has it: "
        f"max batch {result['max_batch_size']}, ours with its default queue delay, LitServe's batch_timeout and "
        f"Triton's queue delay {result['batch_timeout_ms']:g} ms; KServe's Python server has no batcher. "
        f"ONNX Runtime intra-op threads everywhere: {result['threads'] or 'its default'}. Peers: "
        + ", ".join(f"{k} {v}" for k, v in result["peer_versions"].items())
    )
    return head + "\n\n" + report.table(result["rows"], cols)


def plot(result: dict, path: Path) -> None:
    """Throughput and p99 against concurrency, one line per server and protocol."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for key in dict.fromkeys((r["server"], r["protocol"]) for r in result["rows"]):
        rows = [r for r in result["rows"] if (r["server"], r["protocol"]) == key]
        n = [r["connections"] for r in rows]
        axes[0].plot(n, [r["rps"] for r in rows], "o-", label=f"{key[0]} ({key[1]})")
        axes[1].plot(n, [r["p99_ms"] for r in rows], "o-", label=f"{key[0]} ({key[1]})")
    for ax, title in zip(axes, ("throughput (req/s)", "p99 latency (ms)"), strict=True):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("concurrent connections")
        ax.set_title(f"{result['preset']}: {title}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
