"""`plans-bench checks` in seconds: every check timed, every time positive, the shares computed from the p50s."""

from __future__ import annotations

import json
import os

import pytest

from bench import checks
from service.shm_region import SHM_DIR

ROWS = 14  # 4 decoder checks, 4 admission checks, 4 shared-memory checks, tracing off and at 1%


def test_checks_smoke_times_every_check(tmp_path):
    latency = tmp_path / "latency.json"
    rows = [
        {"preset": "wote", "batch": 1, "path": "service msgpack", "median_ms": 2.0},
        {"preset": "wote", "batch": 1, "path": "service v2", "median_ms": 4.0},
        {"preset": "wote", "batch": 4, "path": "service msgpack", "median_ms": 99.0},  # not B=1: not used
    ]
    latency.write_text(json.dumps({"rows": rows}))
    opts = checks.Options(tiny=True, runs=3, target_ms=1.0, latency=latency, out=tmp_path, command=("checks",))
    result = checks.run(opts)
    saved = json.loads((tmp_path / "checks.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(result["rows"])) and len(saved["rows"]) == ROWS
    assert saved["p50_ms"] == {"msgpack": 2.0, "v2": 4.0}
    names = [r["check"] for r in saved["rows"]]
    assert len(set(names)) == ROWS and all(r["calls_per_run"] >= 1 for r in saved["rows"])
    for r in saved["rows"]:
        assert r["checked_us"] > 0 and (r["plain_us"] is None or r["plain_us"] > 0), r
        if r["plain_us"] is None:
            assert r["added_us"] == pytest.approx(r["checked_us"])
    for r in saved["rows"]:
        if r["per"] == "registration":
            assert r["share_of_msgpack_p50"] is None
        else:
            assert r["share_of_msgpack_p50"] == pytest.approx(r["added_us"] / 2000.0)
        if r["path"] == "v2":
            assert r["share_of_path_p50"] == pytest.approx(r["added_us"] / 4000.0)
    table = (tmp_path / "checks.md").read_text()
    assert sum(line.startswith("| ") for line in table.splitlines()) == ROWS + 1  # the header and every check
    assert all(n in table for n in names)
    assert not list(SHM_DIR.glob(f"plans_bench_checks_{os.getpid()}*"))  # the bench's region is removed
