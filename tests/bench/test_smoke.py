"""Smoke runs of each benchmark at tiny sizes, for seconds: they run end to end, write their results,
and the figures obey properties that hold whatever the machine's speed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench import latency, load
from bench.peers import PEERS
from bench.timing import Budget

QUICK = Budget(iters=10, seconds=0.3, warmup=1)


def test_latency_smoke_has_every_path_and_checks_outputs(tiny_wote, tmp_path):
    opts = latency.Options(presets=("wote",), batches=(1, 2), budget=QUICK, tiny=True, out=tmp_path)
    result = latency.run(opts)  # the service paths assert their outputs equal in-process ORT's
    paths = {(r["batch"], r["path"]) for r in result["rows"] if "median_ms" in r}
    want = {
        "torch eager",
        "ort disable",
        "ort basic",
        "ort extended",
        "ort all",
        "ort fp16",
        *(f"service {t}" for t in opts.transports),
    }
    assert paths == {(b, p) for b in (1, 2) for p in want}
    assert all(r["ratio_to_ort"] == 1.0 for r in result["rows"] if r["path"] == latency.BASELINE)
    assert result["floor"]["wote"]["flops_per_sample"] > 0
    assert json.loads((tmp_path / "latency.json").read_text())["rows"] and (tmp_path / "latency.png").stat().st_size > 0


def test_load_smoke_counts_requests_paces_the_open_loop_and_the_client_costs_less(tiny_wote, needs_wrk, tmp_path):
    opts = load.Options(
        concurrency=(1, 4), rates=(40.0,), duration_s=1.0, warmup_s=0.0, budget=QUICK, tiny=True, out=tmp_path
    )
    result = load.run(opts)
    rows = result["rows"]
    assert [(r["mode"], r["loop"], r["connections"]) for r in rows] == [
        ("on", "closed", 1),
        ("on", "closed", 4),
        ("on", "open", 64),
        ("off", "closed", 1),
        ("off", "closed", 4),
        ("off", "open", 64),
    ]
    for r in rows:
        assert r["errors"] == 0 and r["rps"] > 0 and r["p50_ms"] <= r["p95_ms"] <= r["p99_ms"]
        assert r["client_cpu_s"] < r["server_cpu_s"]  # wrk is the cheaper side
    for r in (r for r in rows if r["loop"] == "open"):  # paced at 40/s, not as fast as the server answers
        assert r["late"] == 0 and 0.75 * 40 <= r["rps"] <= 1.1 * 40
    assert (tmp_path / "load.png").stat().st_size > 0


@pytest.mark.parametrize("peer", sorted(PEERS))
def test_peers_smoke_each_peer_answers_as_in_process_ort_and_is_measured(peer, tiny_wote, needs_wrk, tmp_path):
    from bench.peers import compare

    if not PEERS[peer].python.exists():
        pytest.skip(f"{PEERS[peer].python} absent: `plans-bench peers --peers {peer}` creates it (minutes)")
    opts = compare.Options(
        peers=(peer,), our_protocols=("v2",), concurrency=(2,), duration_s=1.0, warmup_s=0.0, tiny=True, out=tmp_path
    )
    result = compare.run(opts)  # checks each server's answer against in-process ORT's
    protocol = PEERS[peer].protocol
    servers = {(r["server"], r["protocol"]) for r in result["rows"]}
    assert servers == {("plans", "v2"), ("plans", protocol), (peer, protocol)}
    assert all(r["errors"] == 0 and r["rps"] > 0 for r in result["rows"])
    assert all(r["ours_throughput_x"] == 1.0 for r in result["rows"] if r["server"] == "plans")


def test_gpu_script_runs_the_cpu_path_and_prints_the_table_last(tiny_wote, tmp_path):
    root = Path(__file__).resolve().parents[2]
    cmd = [
        "bash",
        str(root / "bench" / "gpu.sh"),
        "--tiny",
        "--presets",
        "wote",
        "--batches",
        "1,2",
        "--seconds",
        "0.2",
        "--out",
        str(tmp_path),
    ]
    out = subprocess.run(
        cmd, cwd=root, capture_output=True, text=True, timeout=120, env={"PY": sys.executable, "PATH": "/usr/bin:/bin"}
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    table = out.stdout.strip().splitlines()
    assert table[-1].startswith("| wote | 2 | tensorrt fp16 |")  # the table is the last thing printed
    assert any(line.startswith("| wote | 1 | cpu |") and "reference" in line for line in table)
