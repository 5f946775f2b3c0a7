"""The load generator: Debian's `wrk` (C, epoll, one thread) POSTing one fixed body through `post.lua`,
closed loop (N connections) or open loop (a fixed arrival rate). Its own CPU time is measured too, to
show that it costs less than the server it drives."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

LUA = Path(__file__).resolve().parent / "post.lua"
MARK = "PLANS_BENCH_JSON "
# the plans service's route for each body wrk can send (bench.wire.BODIES)
ROUTES = {
    "msgpack": "/v1/models/{model}/predict",
    "json": "/v1/models/{model}/predict",
    "v2": "/v2/models/{model}/infer",
}


@dataclass(frozen=True)
class Body:
    """One request: its bytes, content type and an optional extra header (`Name: value`)."""

    data: bytes
    content_type: str
    header: str = ""
    samples: int = 1  # batch size B the request carries


def wrk_binary() -> str:
    """The wrk executable, or a message that says how to install it."""
    path = shutil.which("wrk")
    if path is None:
        raise RuntimeError("wrk is not installed: `apt-get install -y wrk` (or `make bench-deps`)")
    return path


def run_wrk(
    url: str, body: Body, connections: int, duration_s: float, rate: float = 0.0, timeout_s: float = 10.0
) -> dict:
    """One wrk run: throughput, latency percentiles (ms), errors, and the client's CPU seconds."""
    with tempfile.NamedTemporaryFile(prefix="plans-bench-", suffix=".body") as f:
        f.write(body.data)
        f.flush()
        env = {
            **os.environ,
            "PLANS_BENCH_BODY": f.name,
            "PLANS_BENCH_CONTENT_TYPE": body.content_type,
            "PLANS_BENCH_HEADER": body.header,
            "PLANS_BENCH_RATE": str(rate),
        }
        cmd = [
            wrk_binary(),
            "-t1",
            f"-c{connections}",
            f"-d{max(1, round(duration_s))}s",
            f"--timeout={timeout_s:g}s",
            "-s",
            str(LUA),
            url,
        ]
        with tempfile.TemporaryFile() as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
            usage = wait_bounded(proc, duration_s + timeout_s + 30)
            out.seek(0)
            text = out.read().decode(errors="replace")
    return parse(text, body.samples, usage.ru_utime + usage.ru_stime)


def wait_bounded(proc: subprocess.Popen, limit_s: float):
    """Reap the process within `limit_s` (killed past it); its resource usage (CPU times)."""
    deadline = time.monotonic() + limit_s
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() > deadline:
            proc.kill()
            _, status, usage = os.wait4(proc.pid, 0)
            break
        time.sleep(0.05)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return usage


def parse(text: str, samples: int, client_cpu_s: float) -> dict:
    """wrk's output (our JSON line) -> requests/s, samples/s, latency ms, errors."""
    lines = [ln for ln in text.splitlines() if ln.startswith(MARK)]
    if not lines:
        raise RuntimeError(f"wrk printed no result:\n{text[-2000:]}")
    r = json.loads(lines[-1][len(MARK) :])
    seconds = r["duration_us"] / 1e6
    ok = r["requests"] - r["errors"]["status"]
    return {
        "requests": r["requests"],
        "ok": ok,
        "seconds": seconds,
        "rps": ok / seconds,
        "samples_per_s": ok * samples / seconds,
        "latency_ms": {k: v / 1e3 for k, v in r["latency_us"].items()},
        "errors": sum(r["errors"].values()),
        "errors_by_kind": r["errors"],
        "late": r["late"],
        "client_cpu_s": client_cpu_s,
    }
