"""The supervisor's crash-loop detection: a worker that dies young is restarted after a backoff that doubles, and
the server stops only after MAX_FAST_CRASHES of them in a row; a worker that dies after serving a while is restarted
at once, however often. References: the supervisor's own log of each start (its times bound the waits from below,
so a busy machine cannot fail them), its children's pids, and its exit status."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import httpx
import psutil

from bench import server as bench_server
from service import workers
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body

SUPERVISOR = """
import logging, os, sys
from service import workers
logging.basicConfig(level=logging.INFO, format="%(created).3f %(message)s")
workers.QUICK_DEATH_S = float(sys.argv[2])
sys.exit(workers.Supervisor(1, [sys.executable, "-c", sys.argv[1]], dict(os.environ), 2.0).run())
"""
STARTED = re.compile(r"^(\d+\.\d+) worker 0 started \(pid (\d+)\)", re.M)
SLEEPER = (  # drains (exits 0) on SIGTERM, and says when it can: a file named after its pid in $READY_DIR
    "import os, signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0)); "
    "open(os.path.join(os.environ['READY_DIR'], str(os.getpid())), 'w').close(); time.sleep(120)"
)


def supervise(worker: str, quick_death_s: float = workers.QUICK_DEATH_S, ready_dir: str = "") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", SUPERVISOR, worker, str(quick_death_s)],
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, READY_DIR=ready_dir),
    )


def children(pid: int) -> list[int]:
    return [c.pid for c in psutil.Process(pid).children()]


def wait_for(condition, timeout_s: float = 60.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_a_crash_loop_is_restarted_with_doubling_waits_and_stops_the_server_after_max_fast_crashes():
    sup = supervise("import sys; sys.exit(1)")
    _, log = sup.communicate(timeout=120)
    starts = [float(t) for t, _ in STARTED.findall(log)]
    assert sup.returncode == 1, log
    assert len(starts) == workers.MAX_FAST_CRASHES, log  # the first start and a restart after each crash but the last
    gaps = [b - a for a, b in zip(starts[:-1], starts[1:], strict=True)]
    assert all(gap >= workers.backoff(k + 1) - 0.01 for k, gap in enumerate(gaps)), (gaps, log)  # 0.5, 1, 2, 4 s
    assert f"{workers.MAX_FAST_CRASHES} fast crashes in a row: stopping" in log


def test_a_fresh_worker_killed_is_replaced_and_the_supervisor_keeps_running(tmp_path):
    sup = supervise(SLEEPER, ready_dir=str(tmp_path))
    try:
        wait_for(lambda: len(children(sup.pid)) == 1, what="no worker started")
        first = children(sup.pid)[0]
        os.kill(first, signal.SIGKILL)  # within a second of its start: the old rule stopped the whole server here
        wait_for(lambda: children(sup.pid) not in ([], [first]), what="the killed worker was not replaced")
        second = children(sup.pid)[0]
        os.kill(second, signal.SIGKILL)  # the replacement too, as young
        wait_for(lambda: children(sup.pid) not in ([], [second]), what="the second worker was not replaced")
        assert sup.poll() is None
        third = children(sup.pid)[0]
        wait_for(lambda: (tmp_path / str(third)).exists(), what="the third worker never got going")
    finally:
        sup.send_signal(signal.SIGTERM)
        _, log = sup.communicate(timeout=30)
    assert sup.returncode == 0, log  # the last worker drained on SIGTERM
    assert "restarting in 0.5 s (fast crashes in a row: 1)" in log and "fast crashes in a row: 2)" in log, log


def test_a_worker_that_served_a_while_before_dying_is_restarted_at_once_and_never_given_up():
    sup = supervise("import sys, time; time.sleep(0.6); sys.exit(1)", quick_death_s=0.3)  # each outlives "young"
    seen = ""
    try:
        deadline = time.monotonic() + 60
        while len(STARTED.findall(seen)) < workers.MAX_FAST_CRASHES + 2:  # past where a crash loop is given up
            assert time.monotonic() < deadline and sup.poll() is None, seen
            seen += sup.stderr.readline()
    finally:
        sup.send_signal(signal.SIGTERM)
        sup.communicate(timeout=30)
    assert "restarting in 0.0 s (fast crashes in a row: 0)" in seen, seen


def test_plans_serve_replaces_a_fresh_worker_killed_and_keeps_answering(tiny, tmp_path):
    env = {"PLANS_MODELS": "wote", "PLANS_THREADS": "1", "PLANS_DRAIN_TIMEOUT_S": "5", "PLANS_GRPC_PORT": "0"}
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=5)
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", env, workers=2) as srv:
        wait_for(lambda: len(children(srv.proc.pid)) == 2, what="two workers")
        before = set(children(srv.proc.pid))
        victim = min(before)
        os.kill(victim, signal.SIGKILL)
        wait_for(lambda: len(set(children(srv.proc.pid)) - before) == 1, what=srv.log.read_text()[-2000:])
        fresh = (set(children(srv.proc.pid)) - before).pop()
        os.kill(fresh, signal.SIGKILL)  # seconds after its start, still loading its models
        wait_for(lambda: len(set(children(srv.proc.pid)) - before - {fresh}) == 1, what=srv.log.read_text()[-2000:])
        assert srv.proc.poll() is None, srv.log.read_text()[-2000:]
        answers = [
            httpx.post(
                f"{srv.url}/v1/models/wote/predict",
                content=msgpack_body(inputs),
                headers={"Content-Type": "application/msgpack"},
                timeout=60,
            )
            for _ in range(4)
        ]
    assert [a.status_code for a in answers] == [200] * 4
