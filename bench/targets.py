"""`plans-bench targets`: read the latest latency, load and peers results and write the headline:
each speed target's measured ratio, met or not, with the command that measured it (out/README.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench import cli

PRESET = "wote"  # the targets are stated on the wote graph


def add_arguments(p: argparse.ArgumentParser) -> None:
    cli.add_results(p, "README")  # --tiny is accepted, as by every subcommand, and has nothing to change here


def main(args: argparse.Namespace, command: tuple[str, ...]) -> None:
    print(write(args.out, args.name))


def _load(out: Path, name: str) -> dict | None:
    path = out / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _cell(rows: list[dict], **match) -> dict | None:
    return next((r for r in rows if all(r.get(k) == v for k, v in match.items()) and "median_ms" in r), None)


def latency_targets(lat: dict) -> list[dict]:
    """ORT vs torch eager at B=1; every service transport's p50 at B=1 over in-process ORT."""
    rows, out = lat["rows"], []
    ort, torch = (
        _cell(rows, preset=PRESET, batch=1, path="ort all"),
        _cell(rows, preset=PRESET, batch=1, path="torch eager"),
    )
    if ort and torch:
        out.append(
            {
                "target": "ONNX Runtime (all) >= 1.5x faster than torch eager, B=1",
                "measured": torch["median_ms"] / ort["median_ms"],
                "goal": ">= 1.5",
                "met": torch["median_ms"] / ort["median_ms"] >= 1.5,
                "detail": f"torch {torch['median_ms']:.2f} ms, ORT {ort['median_ms']:.2f} ms",
                "command": lat["command"],
            }
        )
    goals = {
        ("wote", "msgpack"): 1.5,
        ("wote", "msgpack-fp16"): 1.35,
        ("wote", "shm"): 1.15,
        ("wote", "v2"): 1.5,
        ("resworld", "shm"): 1.1,
    }  # issues 6, 9 and 13
    for r in rows:
        t = r["path"].removeprefix("service ")
        listed = r["preset"] == PRESET or (r["preset"], t) in goals
        if listed and r["batch"] == 1 and r["path"].startswith("service ") and "median_ms" in r:
            goal = goals.get((r["preset"], t))
            base = _cell(rows, preset=r["preset"], batch=1, path="ort all")
            out.append(
                {
                    "target": f"{r['preset']} service p50 over {t}, B=1, / in-process ORT",
                    "measured": r["ratio_to_ort"],
                    "goal": f"<= {goal}" if goal else "-",
                    "met": (r["ratio_to_ort"] <= goal) if goal else None,
                    "detail": f"{r['median_ms']:.2f} ms vs {base['median_ms']:.2f} ms",
                    "command": lat["command"],
                }
            )
    return out


def best_in_process(rows: list[dict], preset: str, batch: int) -> dict | None:
    """The fastest in-process ONNX Runtime configuration of the run at this batch (optimisation level, fp16)."""
    cells = [r for r in rows if r["preset"] == preset and r["batch"] == batch and r["path"].startswith("ort ")]
    return min((r for r in cells if "median_ms" in r), key=lambda r: r["median_ms"], default=None)


def lone_request_targets(lat: dict) -> list[dict]:
    """Issue 25's B=1 goals: msgpack and shared memory over the best in-process configuration (named), and gRPC's
    p50 over V2 binary's."""
    rows, out = lat["rows"], []
    best = best_in_process(rows, PRESET, 1)
    for transport, goal in (("msgpack", 3.0), ("shm", 1.5)):
        r = _cell(rows, preset=PRESET, batch=1, path=f"service {transport}")
        if best and r:
            x = r["median_ms"] / best["median_ms"]
            out.append(
                {
                    "target": f"{PRESET} service p50 over {transport}, B=1, / the best in-process configuration",
                    "measured": x,
                    "goal": f"<= {goal:g}",
                    "met": x <= goal,
                    "detail": f"{r['median_ms']:.2f} ms vs {best['median_ms']:.2f} ms ({best['path']})",
                    "command": lat["command"],
                }
            )
    grpc, v2 = (_cell(rows, preset=PRESET, batch=1, path=f"service {t}") for t in ("grpc", "v2"))
    if grpc and v2:
        x = grpc["median_ms"] / v2["median_ms"]
        out.append(
            {
                "target": f"{PRESET} gRPC p50 / V2 binary p50, B=1",
                "measured": x,
                "goal": "<= 1",
                "met": x <= 1.0,
                "detail": f"{grpc['median_ms']:.2f} ms vs {v2['median_ms']:.2f} ms",
                "command": lat["command"],
            }
        )
    return out


def cpu_ms(row: dict) -> float | None:
    """The server's CPU per request of a load row, in ms (rows of older results lack it)."""
    if "server_cpu_s" not in row or not row.get("requests"):
        return None
    return 1e3 * row["server_cpu_s"] / row["requests"]


def cpu_per_request(row: dict) -> str:
    """The server's CPU per request of a load row, against issue 13's goal (rows of older results lack it)."""
    ms = cpu_ms(row)
    return "" if ms is None else f", server CPU {ms:.1f} ms/request (goal <= 3)"


def load_targets(load: dict) -> list[dict]:
    """Saturated service (16 connections, batching on) over in-process ORT throughput at B=16; and batching off."""
    out = []
    for mode in ("on", "off"):
        r = next(
            (r for r in load["rows"] if r["mode"] == mode and r["loop"] == "closed" and r["connections"] == 16), None
        )
        if r:
            ort = load["ort_in_process"]
            out.append(
                {
                    "target": (
                        f"service at 16 connections, batching {mode}, / in-process ORT B={ort['batch']} throughput"
                    ),
                    "measured": r["ratio_to_ort"],
                    "goal": ">= 0.8" if mode == "on" else "-",
                    "met": r["ratio_to_ort"] >= 0.8 if mode == "on" else None,
                    "detail": (
                        f"{r['samples_per_s']:.0f} vs {ort['samples_per_s']:.0f} samples/s, p99 {r['p99_ms']:.1f} ms"
                        + cpu_per_request(r)
                    ),
                    "command": load["command"],
                }
            )
    return out


def perf_shm(perf: dict) -> tuple[float, float | None, str] | None:
    """perf_analyzer's HTTP with system shared memory at concurrency 16: (throughput over its run's in-process B=16,
    server CPU ms per request, command); None for a run without them (older results lack the reference)."""
    key = (PRESET, "perf_analyzer", "http-shm", 16)
    row = next((r for r in perf["rows"] if (r["preset"], r["client"], r["transport"], r["concurrency"]) == key), {})
    ratios = [x for x in perf.get("ratios", []) if (x["preset"], x["concurrency"]) == (PRESET, 16)]
    ratio = ratios[0].get("perf_http_shm_over_ort") if ratios else None
    return None if ratio is None else (ratio, row.get("server_cpu_ms"), perf["command"])


def saturated_targets(load: dict | None, perf: dict | None) -> list[dict]:
    """Issue 25's saturated goals at 16 concurrent requests, batching on: throughput over in-process B=16 and the
    server's CPU per request. msgpack from `bench-load` (wrk); shared memory from `bench-perf` (perf_analyzer's
    `http-shm`, with its own in-process reference), since wrk cannot send it. A run that lacks one: not measured."""
    measured: dict[str, tuple[float | None, float | None, str]] = {}
    if load is not None and load.get("transport", "msgpack") == "msgpack":
        r = next(
            (r for r in load["rows"] if r["mode"] == "on" and r["loop"] == "closed" and r["connections"] == 16), None
        )
        if r is not None:
            measured["msgpack"] = (r["ratio_to_ort"], cpu_ms(r), load["command"])
    shm = perf_shm(perf) if perf is not None else None
    if shm is not None:
        measured["shm"] = shm
    out = []
    for name, (ratio_goal, cpu_goal) in {"msgpack": (0.55, 2.2), "shm": (0.8, 1.6)}.items():
        ratio, cpu, command = measured.get(
            name, (None, None, "make bench-load" if name == "msgpack" else "make bench-perf")
        )
        for target, value, goal, unit in (
            (f"{name} at 16 connections / in-process ORT B=16 throughput", ratio, ratio_goal, ">="),
            (f"{name} at 16 connections: server CPU ms per request", cpu, cpu_goal, "<="),
        ):
            out.append(
                {
                    "target": target,
                    "measured": value,
                    "goal": f"{unit} {goal:g}",
                    "met": None if value is None else (value >= goal if unit == ">=" else value <= goal),
                    "detail": "not measured by the latest run" if value is None else "",
                    "command": command,
                    "unit": "ms" if "CPU" in target else "x",
                }
            )
    return out


def grpc_saturated_targets(perf: dict, concurrency: float = 16) -> list[dict]:
    """gRPC over HTTP V2 saturated, both driven by perf_analyzer (the same C++ client) at `concurrency`."""
    out = []
    for r in perf.get("ratios", []):
        if r["preset"] == PRESET and r["concurrency"] == concurrency:
            x = r["perf_grpc_over_perf_http"]
            out.append(
                {
                    "target": f"{PRESET} gRPC / HTTP V2 throughput, perf_analyzer, concurrency {concurrency:g}",
                    "measured": x,
                    "goal": ">= 1",
                    "met": x >= 1.0,
                    "detail": "",
                    "command": perf["command"],
                }
            )
    return out


def peer_targets(peers: dict, connections: int = 16) -> list[dict]:
    """Ours over each peer's throughput at `connections`, with lower p99: same bytes, and our fastest protocol."""
    goals, out = {"litserve": 3.0, "kserve": 10.0, "triton": 2.0}, []
    for r in peers["rows"]:
        if r["server"] in goals and r["connections"] == connections:
            for kind, x, p99 in (
                ("same bytes: " + r["protocol"], r["ours_throughput_x"], r["p99_vs_ours_x"]),
                ("our fastest: " + r["ours_best"], r["ours_best_throughput_x"], r["p99_vs_ours_best_x"]),
            ):
                out.append(
                    {
                        "target": f"ours / {r['server']} throughput at {connections} connections ({kind})",
                        "measured": x,
                        "goal": f">= {goals[r['server']]:g}, p99 lower",
                        "met": x >= goals[r["server"]] and p99 > 1.0,
                        "detail": f"its p99 / ours {p99:.2f}",
                        "command": peers["command"],
                    }
                )
    return out


def write(out: Path, name: str = "README") -> str:
    """out/<name>.md: machine, targets table, the plots and links to every table."""
    lat, load, peers, perf = (_load(out, n) for n in ("latency", "load", "peers", "perf"))
    rows = [
        *(latency_targets(lat) + lone_request_targets(lat) if lat else []),
        *(load_targets(load) if load else []),
        *saturated_targets(load, perf),
        *(grpc_saturated_targets(perf) if perf else []),
        *(peer_targets(peers) if peers else []),
    ]
    m = next((r["machine"] for r in (lat, load, peers, perf) if r), {})
    lines = [
        "# Benchmark results",
        "",
        f"Machine: {m.get('cores')} x {m.get('cpu')}, {m.get('memory_gib')} GiB, "
        f"onnxruntime {m.get('onnxruntime')}, torch {m.get('torch')}.",
        "How each figure is measured: [docs/bench.md](../../docs/bench.md). "
        "Each file below starts with its command, time and load average.",
        "",
        "| target | measured | goal | met | detail | command |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        met = "-" if r["met"] is None else ("yes" if r["met"] else "**no**")
        measured = "-" if r["measured"] is None else f"{r['measured']:.2f}{r.get('unit', 'x')}"
        lines.append(f"| {r['target']} | {measured} | {r['goal']} | {met} | {r['detail']} | `{r['command']}` |")
    if (out / "analysis.md").exists():  # the hand-written reading of these figures, kept beside them
        lines += ["", (out / "analysis.md").read_text().strip()]
    for part, title in (("latency", "Latency"), ("load", "Load"), ("peers", "Peers"), ("profile", "Profile")):
        if (out / f"{part}.md").exists():
            text = (out / f"{part}.md").read_text().strip()
            body = "\n".join("#" + ln if ln.startswith("## ") else ln for ln in text.splitlines())
            image = [f"![{part}]({part}.png)", ""] if (out / f"{part}.png").exists() else []
            lines += ["", f"## {title}", "", *image, body]
    text = "\n".join(lines) + "\n"
    (out / f"{name}.md").write_text(text)
    return text
