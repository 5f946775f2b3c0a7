"""The headline reads each target off the result files: ratios and verdicts against hand-made results."""

from __future__ import annotations

import json

import pytest

from bench import targets

MACHINE = {"cores": 2, "cpu": "test cpu", "memory_gib": 1.0, "onnxruntime": "x", "torch": "y"}


def write_results(out):
    lat = {
        "command": "plans-bench latency",
        "machine": MACHINE,
        "rows": [
            {"preset": "wote", "batch": 1, "path": "torch eager", "median_ms": 6.0},
            {"preset": "wote", "batch": 1, "path": "ort all", "median_ms": 2.0, "ratio_to_ort": 1.0},
            {"preset": "wote", "batch": 1, "path": "service msgpack", "median_ms": 3.2, "ratio_to_ort": 1.6},
            {"preset": "wote", "batch": 1, "path": "service json", "median_ms": 9.0, "ratio_to_ort": 4.5},
            {"preset": "resworld", "batch": 1, "path": "ort all", "median_ms": 50.0, "ratio_to_ort": 1.0},
            {"preset": "resworld", "batch": 1, "path": "service msgpack", "median_ms": 80.0, "ratio_to_ort": 1.6},
            {"preset": "resworld", "batch": 1, "path": "service shm", "median_ms": 52.5, "ratio_to_ort": 1.05},
        ],
    }
    load = {
        "command": "plans-bench load",
        "machine": MACHINE,
        "ort_in_process": {"batch": 16, "samples_per_s": 1000.0},
        "rows": [
            {
                "mode": "on",
                "loop": "closed",
                "connections": 16,
                "samples_per_s": 850.0,
                "ratio_to_ort": 0.85,
                "p99_ms": 30.0,
            },
            {
                "mode": "off",
                "loop": "closed",
                "connections": 16,
                "samples_per_s": 400.0,
                "ratio_to_ort": 0.4,
                "p99_ms": 60.0,
            },
        ],
    }
    peers = {
        "command": "plans-bench peers",
        "machine": MACHINE,
        "rows": [
            {
                "server": "litserve",
                "protocol": "json",
                "connections": 16,
                "ours_throughput_x": 2.0,
                "p99_vs_ours_x": 1.5,
                "ours_best": "msgpack",
                "ours_best_throughput_x": 3.5,
                "p99_vs_ours_best_x": 2.0,
            },
            {
                "server": "kserve",
                "protocol": "v2",
                "connections": 16,
                "ours_throughput_x": 12.0,
                "p99_vs_ours_x": 0.9,
                "ours_best": "msgpack",
                "ours_best_throughput_x": 12.5,
                "p99_vs_ours_best_x": 1.2,
            },
        ],
    }
    for name, r in (("latency", lat), ("load", load), ("peers", peers)):
        (out / f"{name}.json").write_text(json.dumps(r))


def test_targets_ratios_and_verdicts_match_the_results(tmp_path):
    write_results(tmp_path)
    got = {
        r["target"]: (r["measured"], r["met"])
        for r in [
            *targets.latency_targets(json.loads((tmp_path / "latency.json").read_text())),
            *targets.load_targets(json.loads((tmp_path / "load.json").read_text())),
            *targets.peer_targets(json.loads((tmp_path / "peers.json").read_text())),
        ]
    }
    assert got["ONNX Runtime (all) >= 1.5x faster than torch eager, B=1"] == (pytest.approx(3.0), True)
    assert got["wote service p50 over msgpack, B=1, / in-process ORT"] == (1.6, False)
    assert got["wote service p50 over json, B=1, / in-process ORT"] == (4.5, None)  # no goal for JSON
    assert got["resworld service p50 over shm, B=1, / in-process ORT"] == (1.05, True)
    assert "resworld service p50 over msgpack, B=1, / in-process ORT" not in got  # resworld has a goal for shm only
    assert got["service at 16 connections, batching on, / in-process ORT B=16 throughput"] == (0.85, True)
    assert got["ours / litserve throughput at 16 connections (same bytes: json)"] == (2.0, False)
    assert got["ours / litserve throughput at 16 connections (our fastest: msgpack)"] == (3.5, True)
    assert got["ours / kserve throughput at 16 connections (same bytes: v2)"] == (
        12.0,
        False,
    )  # its p99 is lower than ours
    assert got["ours / kserve throughput at 16 connections (our fastest: msgpack)"] == (12.5, True)
    assert "| ONNX Runtime (all) >= 1.5x faster than torch eager, B=1 | 3.00x |" in targets.write(tmp_path)
