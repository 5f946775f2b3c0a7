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


def test_issue_25_goals_read_the_best_in_process_configuration_and_every_run(tmp_path):
    """By hand: the best in-process B=1 call is `ort fp16` (1.6 ms, not `ort all`), so msgpack 4.0 ms is 2.5x
    (<= 3 met) and shm 3.2 ms 2.0x (<= 1.5 missed); gRPC 5.5 / V2 5.0 = 1.1 (missed); msgpack at 16 connections
    0.6x (met) at 1000 CPU ms over 400 requests = 2.5 ms (missed); shared memory from perf_analyzer's http-shm
    at 16: 0.7x its in-process reference (missed) at 1.5 ms a request (met); gRPC / HTTP at 16: 0.9 (missed). A
    perf run without the in-process reference (older results) leaves shared memory not measured."""
    rows = [
        {"preset": "wote", "batch": 1, "path": "ort all", "median_ms": 2.0},
        {"preset": "wote", "batch": 1, "path": "ort fp16", "median_ms": 1.6},
        {"preset": "wote", "batch": 4, "path": "ort basic", "median_ms": 1.0},  # another batch: not a B=1 reference
        {"preset": "wote", "batch": 1, "path": "torch eager", "median_ms": 1.0},  # not ONNX Runtime
        {"preset": "wote", "batch": 1, "path": "service msgpack", "median_ms": 4.0, "ratio_to_ort": 4.0 / 2.0},
        {"preset": "wote", "batch": 1, "path": "service shm", "median_ms": 3.2, "ratio_to_ort": 3.2 / 2.0},
        {"preset": "wote", "batch": 1, "path": "service grpc", "median_ms": 5.5, "ratio_to_ort": 5.5 / 2.0},
        {"preset": "wote", "batch": 1, "path": "service v2", "median_ms": 5.0, "ratio_to_ort": 5.0 / 2.0},
    ]
    lat = {"command": "plans-bench latency", "rows": rows}
    row16 = {"mode": "on", "loop": "closed", "connections": 16, "ratio_to_ort": 0.6, "server_cpu_s": 1.0}
    load = {
        "command": "plans-bench load",
        "transport": "msgpack",
        "ort_in_process": {"batch": 16, "samples_per_s": 1000.0},
        "rows": [row16 | {"requests": 400, "samples_per_s": 600.0, "p99_ms": 40.0}],
    }
    shm_row = {"preset": "wote", "client": "perf_analyzer", "transport": "http-shm", "concurrency": 16.0}
    ratio16 = {"preset": "wote", "concurrency": 16.0, "perf_grpc_over_perf_http": 0.9, "perf_http_shm_over_ort": 0.7}
    perf = {"command": "plans-bench perf", "rows": [shm_row | {"server_cpu_ms": 1.5}], "ratios": [ratio16]}
    got = {
        r["target"]: r
        for r in [
            *targets.lone_request_targets(lat),
            *targets.saturated_targets(load, perf),
            *targets.grpc_saturated_targets(perf),
        ]
    }

    def check(target: str, measured: float | None, met: bool | None) -> None:
        assert (got[target]["measured"], got[target]["met"]) == (pytest.approx(measured) if measured else None, met)

    check("wote service p50 over msgpack, B=1, / the best in-process configuration", 2.5, True)
    assert "(ort fp16)" in got["wote service p50 over msgpack, B=1, / the best in-process configuration"]["detail"]
    check("wote service p50 over shm, B=1, / the best in-process configuration", 2.0, False)
    check("wote gRPC p50 / V2 binary p50, B=1", 1.1, False)
    check("msgpack at 16 connections / in-process ORT B=16 throughput", 0.6, True)
    check("msgpack at 16 connections: server CPU ms per request", 2.5, False)
    check("shm at 16 connections / in-process ORT B=16 throughput", 0.7, False)
    check("shm at 16 connections: server CPU ms per request", 1.5, True)
    old_perf = perf | {"ratios": [{k: v for k, v in ratio16.items() if k != "perf_http_shm_over_ort"}]}
    unmeasured = {r["target"]: r for r in targets.saturated_targets(None, old_perf)}
    assert unmeasured["shm at 16 connections / in-process ORT B=16 throughput"]["measured"] is None
    assert unmeasured["msgpack at 16 connections: server CPU ms per request"]["met"] is None
    check("wote gRPC / HTTP V2 throughput, perf_analyzer, concurrency 16", 0.9, False)
    for name, result in (("latency", lat), ("load", load), ("perf", perf)):
        (tmp_path / f"{name}.json").write_text(json.dumps(result | {"machine": MACHINE}))
    table = targets.write(tmp_path)
    assert "| msgpack at 16 connections: server CPU ms per request | 2.50ms | <= 2.2 | **no** |" in table
    assert "| shm at 16 connections / in-process ORT B=16 throughput | 0.70x | >= 0.8 | **no** |" in table
