"""`plans-bench priority`: does priority 1 keep its latency while priority-2 traffic saturates the service?

plans-serve at its defaults (PLANS_PRIORITY_LEVELS 2). A probe sends V2 binary requests at `--probe-hz` (one at a
time, paced) with `priority` 1, first alone (its unloaded p99), then while wrk saturates the server over
`--connections` connections with the same request at priority 2; and, as the control, the same probe at priority
2 under the same load (what priority buys). Issue 24's target: loaded p99 <= 1.5x the unloaded p99.
"""

from __future__ import annotations

import argparse
import http.client
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tritonclient.http as triton

from bench import cli, graphs, loadgen, report, server, wire
from bench.soak import Options as SoakOptions
from bench.soak import request_feeds
from model.contract import V2_HEADER

GOAL = 1.5


@dataclass
class Options:
    preset: str = "wote"
    probe_hz: float = 50.0
    seconds: float = 10.0
    connections: int = 16
    tiny: bool = False
    out: Path = Path("bench/results")
    name: str = "priority"
    command: tuple[str, ...] | None = None


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "priority")
    cli.add_shared(p, "preset")
    p.add_argument("--probe-hz", type=float, default=50.0, help="the priority-1 probe's request rate")
    p.add_argument("--seconds", type=float, default=10.0, help="each phase's length")
    p.add_argument("--connections", type=int, default=16, help="wrk connections of the priority-2 load")


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    opts = Options(args.preset, args.probe_hz, args.seconds, args.connections, **cli.results(args, command))
    run(opts)
    cli.print_markdown(args)


def body(feeds: dict[str, np.ndarray], outputs: list[str], priority: int) -> wire.Body:
    """The V2 binary request with Triton's `priority` parameter."""
    inputs, requested, params = wire.v2_request(feeds, outputs)
    data, size = triton.InferenceServerClient.generate_request_body(
        inputs, requested, priority=priority, parameters=params
    )
    return wire.Body(data, "application/octet-stream", f"{V2_HEADER}: {size}", samples=1)


def probe(url: str, model: str, request: wire.Body, hz: float, seconds: float) -> list[float]:
    """Paced requests on one keep-alive connection: each one's latency (ms); a non-200 is an error."""
    host, port = url.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=30)
    name, _, value = request.header.partition(": ")
    headers = {"Content-Type": request.content_type, name: value}
    out, period, end = [], 1.0 / hz, time.monotonic() + seconds
    next_at = time.monotonic()
    while time.monotonic() < end:
        start = time.perf_counter()
        conn.request("POST", f"/v2/models/{model}/infer", body=request.data, headers=headers)
        answer = conn.getresponse()
        answer.read()
        if answer.status != 200:
            raise RuntimeError(f"probe: {answer.status}")
        out.append((time.perf_counter() - start) * 1e3)
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
    conn.close()
    return out


def loaded(url: str, model: str, opts: Options, load: wire.Body, request: wire.Body) -> tuple[list[float], dict]:
    """The probe while wrk saturates the server with `load`."""
    result: dict = {}
    target = f"{url}/v2/models/{model}/infer"
    thread = threading.Thread(
        target=lambda: result.update(loadgen.run_wrk(target, load, opts.connections, opts.seconds + 2))
    )
    thread.start()
    time.sleep(1.0)  # the load is up
    latencies = probe(url, model, request, opts.probe_hz, opts.seconds)
    thread.join()
    return latencies, result


def summary(latencies: list[float]) -> dict[str, float]:
    return {
        "n": len(latencies),
        "p50_ms": float(np.percentile(latencies, 50)),
        "p99_ms": float(np.percentile(latencies, 99)),
    }


def run(opts: Options) -> dict:
    head = report.header(opts.command)
    root = graphs.prepare(opts.preset, opts.tiny).root
    feeds, outputs = request_feeds(root, SoakOptions(preset=opts.preset))
    first, second = body(feeds, outputs, 1), body(feeds, outputs, 2)
    with server.service(root, [opts.preset], opts.out / "logs" / f"{opts.name}.log") as srv:
        alone = summary(probe(srv.url, opts.preset, first, opts.probe_hz, opts.seconds))
        high, load_high = loaded(srv.url, opts.preset, opts, second, first)
        low, load_low = loaded(srv.url, opts.preset, opts, second, second)
    rows = {"unloaded, priority 1": alone, "loaded, priority 1": summary(high), "loaded, priority 2": summary(low)}
    ratio = rows["loaded, priority 1"]["p99_ms"] / alone["p99_ms"]
    result = head | {
        "preset": opts.preset,
        "probe_hz": opts.probe_hz,
        "seconds": opts.seconds,
        "connections": opts.connections,
        "rows": rows,
        "load_rps": {"with priority-1 probe": load_high.get("rps"), "with priority-2 probe": load_low.get("rps")},
        "p99_ratio_priority_1": ratio,
        "goal": GOAL,
        "met": ratio <= GOAL,
    }
    report.write(opts.out, opts.name, result, markdown(result))
    return result


def markdown(result: dict) -> str:
    lines = [
        f"## Priority under load: a {result['probe_hz']:g} req/s probe while wrk saturates with priority 2 "
        f"({result['connections']} connections)",
        "",
        "| probe | n | p50 ms | p99 ms |",
        "|---|---|---|---|",
    ]
    lines += [f"| {k} | {v['n']} | {v['p50_ms']:.2f} | {v['p99_ms']:.2f} |" for k, v in result["rows"].items()]
    met = "met" if result["met"] else "**missed**"
    lines += ["", f"Priority 1 loaded / unloaded p99: {result['p99_ratio_priority_1']:.2f}x (goal <= {GOAL}x): {met}."]
    lines += [f"wrk's own req/s: {result['load_rps']}."]
    return "\n".join(lines) + "\n"
