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


def cpu_per_request(row: dict) -> str:
    """The server's CPU per request of a load row, against issue 13's goal (rows of older results lack it)."""
    if "server_cpu_s" not in row or not row.get("requests"):
        return ""
    return f", server CPU {1e3 * row['server_cpu_s'] / row['requests']:.1f} ms/request (goal <= 3)"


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
    lat, load, peers = _load(out, "latency"), _load(out, "load"), _load(out, "peers")
    rows = [
        *(latency_targets(lat) if lat else []),
        *(load_targets(load) if load else []),
        *(peer_targets(peers) if peers else []),
    ]
    m = next((r["machine"] for r in (lat, load, peers) if r), {})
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
        lines.append(
            f"| {r['target']} | {r['measured']:.2f}x | {r['goal']} | {met} | {r['detail']} | `{r['command']}` |"
        )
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
