"""`plans-serve --workers N`: N worker processes serving one port, and the supervisor that runs them.

Each worker is a whole server (`plans-serve --worker`: its own engines, batcher and event loop) listening on
its own `SO_REUSEPORT` socket, so the kernel spreads new connections over the workers that are listening. The
supervisor holds the port (bound, never listening) so that nothing else takes it, makes a private run directory
that the workers share (prometheus_client's multiprocess files, the /v1/stats events, the shared-memory
registry), passes SIGTERM on to every worker, each of which drains (`service.cli`), and exits 0 once all have.
It never imports prometheus_client's values before `PROMETHEUS_MULTIPROC_DIR` is set: workers are fresh
interpreters that get it in their environment. The design and its alternatives: docs/serving.md.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import FrameType

from service.engine import CPU, creatable

log = logging.getLogger("plans.workers")
STARTUP_FAILURE = 3  # a worker that cannot start exits so (uvicorn's status); the supervisor passes it on
QUICK_DEATH_S = 10.0  # a worker dying sooner than this after its start crashed fast: its restart waits
BACKOFF_S = 0.5  # the wait before restarting after the first fast crash, doubled after each further one
BACKOFF_MAX_S = 30.0
MAX_FAST_CRASHES = 5  # this many fast crashes of one slot in a row: it cannot run here, the server stops
KILL_AFTER_S = 5.0  # past the drain timeout (and uvicorn's grace): a worker still alive is killed
POLL_S = 0.1
CGROUP_CPU_MAX = "/sys/fs/cgroup/cpu.max"  # "QUOTA PERIOD" or "max PERIOD"
READY_DIR = "ready"  # in the run directory: one empty file, named by its pid, per worker that is serving


def cores() -> int:
    """The cores this process may use: its CPU affinity (taskset, cpusets), capped by a cgroup v2 CPU quota
    (a container limited to 2 CPUs on a 64-core node sees all 64 in its affinity)."""
    count = len(os.sched_getaffinity(0))
    try:
        quota, period = Path(CGROUP_CPU_MAX).read_text().split()
    except (OSError, ValueError):
        return count
    return count if quota == "max" else max(1, min(count, math.ceil(int(quota) / int(period))))


def default_workers(providers: list[str]) -> int:
    """One worker per core on CPU; one when a GPU provider can run here (one process, one batcher per device)."""
    return 1 if any(p != CPU and creatable(p) for p in providers) else cores()


def threads_per_worker(workers: int) -> int:
    """ONNX Runtime intra-op threads per session so that workers x threads does not exceed the cores."""
    return max(1, cores() // workers)


def reuse_port_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) with SO_REUSEPORT, not yet listening."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind((host, port))
    sock.set_inheritable(False)
    return sock


def hold_port(host: str, port: int) -> socket.socket:
    """Check that nothing listens on the port (a plain bind would fail), then hold it for the workers.

    The holder is bound with SO_REUSEPORT but never listens, so it takes no connection; only processes of
    this user may join its port, and only once it is bound, so no other server slips in between workers."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((host, port))  # OSError (address in use) when another server has it
        port = probe.getsockname()[1]  # port 0: the one the kernel picked
    return reuse_port_socket(host, port)


def ready_message(host: str, port: int, count: int, models: list[str], grpc_port: int) -> str:
    """The one line that says the server is up: every worker listening, every model loaded and warm."""
    where = f"[{host}]" if ":" in host else host
    grpc = f" (gRPC {where}:{grpc_port})" if grpc_port else ""
    plural = "s" if count != 1 else ""
    return f"ready on http://{where}:{port}{grpc}: {count} worker{plural}, models {', '.join(models)}"


def mark_ready(run_dir: Path) -> None:
    """Called by a worker once it listens with its models warm: the supervisor waits for one file per worker."""
    (run_dir / READY_DIR / str(os.getpid())).touch()


def backoff(fast_crashes: int) -> float:
    """The wait before restarting a worker after `fast_crashes` crashes in a row within QUICK_DEATH_S of its start:
    none after one that had served a while (an OOM kill under load), then BACKOFF_S doubling up to BACKOFF_MAX_S."""
    return 0.0 if fast_crashes == 0 else min(BACKOFF_MAX_S, BACKOFF_S * 2 ** (fast_crashes - 1))


class Supervisor:
    """Start `count` workers, restart one that dies (after a backoff when it keeps dying young: a crash loop stops
    the server), pass SIGTERM/SIGINT on, clean up."""

    def __init__(
        self, count: int, worker_argv: list[str], env: dict[str, str], drain_timeout_s: float, ready: str = ""
    ) -> None:
        self.count, self.worker_argv, self.env = count, worker_argv, env
        self.ready = ready  # logged once, when every worker first serves (PLANS_RUN_DIR/ready has all their pids)
        self.stop_by = float("inf")  # when draining: the moment left workers get SIGKILL
        self.drain_timeout_s = drain_timeout_s
        self.procs: dict[int, tuple[subprocess.Popen, float]] = {}  # slot -> (process, start time)
        self.fast_crashes: dict[int, int] = {}  # slot -> its fast crashes in a row
        self.restart_at: dict[int, float] = {}  # slot -> when its worker is started again
        self.status = 0

    def spawn(self, slot: int) -> None:
        proc = subprocess.Popen(self.worker_argv, env=self.env)
        self.procs[slot] = (proc, time.monotonic())
        log.info("worker %d started (pid %d)", slot, proc.pid)

    def forward(self, sig: int, frame: FrameType | None) -> None:
        """Pass the signal to every worker; each drains on SIGTERM. A second signal kills what is left."""
        if self.stop_by < float("inf"):
            sig = signal.SIGKILL
        self.stop_by = min(self.stop_by, time.monotonic() + self.drain_timeout_s + KILL_AFTER_S)
        self.restart_at.clear()  # stopping: no worker waiting for its restart is started
        for proc, _ in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(sig)

    def run(self) -> int:
        """Serve until every worker has exited; the exit status: 0, or the first failure's."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self.forward)
        for slot in range(self.count):
            self.spawn(slot)
        while self.procs or self.restart_at:
            time.sleep(POLL_S)
            for slot, (proc, started) in list(self.procs.items()):
                if proc.poll() is not None:
                    self.reap(slot, proc, started)
            for slot, due in list(self.restart_at.items()):
                if time.monotonic() >= due:
                    del self.restart_at[slot]
                    self.spawn(slot)
            if time.monotonic() > self.stop_by:
                for proc, _ in self.procs.values():
                    proc.kill()
            self.announce()
        return self.status

    def announce(self) -> None:
        """Log the ready line once every slot's worker serves (and nothing is stopping)."""
        run_dir = self.env.get("PLANS_RUN_DIR")
        if not self.ready or run_dir is None or self.stop_by < float("inf") or len(self.procs) < self.count:
            return
        if all((Path(run_dir, READY_DIR, str(proc.pid))).exists() for proc, _ in self.procs.values()):
            log.info("%s", self.ready)
            self.ready = ""

    def reap(self, slot: int, proc: subprocess.Popen, started: float) -> None:
        """A worker exited: after SIGTERM that is the plan; otherwise restart it (at once, or after a backoff when it
        died young), or stop all when it cannot start or has crashed young MAX_FAST_CRASHES times in a row."""
        del self.procs[slot]
        metrics_dir = self.env.get("PROMETHEUS_MULTIPROC_DIR")
        if metrics_dir:  # its live gauges (requests in flight) leave the sums; its counters stay counted
            for path in Path(metrics_dir).glob(f"gauge_live*_{proc.pid}.db"):
                path.unlink(missing_ok=True)
        if "PLANS_RUN_DIR" in self.env:  # a pid the kernel hands out again must not look ready
            Path(self.env["PLANS_RUN_DIR"], READY_DIR, str(proc.pid)).unlink(missing_ok=True)
        code = proc.returncode
        if self.stop_by < float("inf"):
            # Killed by our SIGTERM (-15): it came before the worker's server had taken over the signal (still
            # importing or loading, not listening: on a busy machine the first worker may be ready seconds before
            # the second) or after it had drained, so no request was cut: it stopped as asked, as one that drained.
            if code not in (0, -signal.SIGTERM) and not self.status:  # killed by another signal: negative
                self.status = code if code > 0 else 1
            return
        if code == STARTUP_FAILURE:  # it said it cannot start (a refused graph, a bad setting): no retry helps
            log.error("worker %d (pid %d) could not start (status %d): stopping", slot, proc.pid, code)
            self.give_up(STARTUP_FAILURE)
            return
        fast = time.monotonic() - started < QUICK_DEATH_S
        self.fast_crashes[slot] = self.fast_crashes.get(slot, 0) + 1 if fast else 0
        crashes = self.fast_crashes[slot]
        if crashes >= MAX_FAST_CRASHES:
            log.error(
                "worker %d (pid %d) exited with status %d, %d fast crashes in a row: stopping",
                slot,
                proc.pid,
                code,
                crashes,
            )
            self.give_up(1)
            return
        delay = backoff(crashes)
        log.error(
            "worker %d (pid %d) exited with status %d; restarting in %.1f s (fast crashes in a row: %d)",
            slot,
            proc.pid,
            code,
            delay,
            crashes,
        )
        self.restart_at[slot] = time.monotonic() + delay

    def give_up(self, status: int) -> None:
        self.status = status
        self.forward(signal.SIGTERM, None)


def serve(
    count: int,
    host: str,
    port: int,
    log_level: str,
    drain_timeout_s: float,
    threads_set: bool,
    models: list[str],
    grpc_port: int,
) -> int:
    """Run `count` workers on host:port (the settings already checked); the supervisor's exit status."""
    holder = hold_port(host, port)
    run_dir = Path(tempfile.mkdtemp(prefix="plans-serve-"))  # mode 0700: this user's workers only
    try:
        (run_dir / "metrics").mkdir()
        (run_dir / READY_DIR).mkdir()
        env = dict(
            os.environ,
            PROMETHEUS_MULTIPROC_DIR=str(run_dir / "metrics"),
            PLANS_RUN_DIR=str(run_dir),
            PLANS_WORKERS=str(count),
        )
        if not threads_set:
            env["PLANS_THREADS"] = str(threads_per_worker(count))
        argv = [
            sys.executable,
            "-m",
            "service.cli",
            "--worker",
            "--host",
            host,
            "--port",
            str(holder.getsockname()[1]),
            "--log-level",
            log_level,
        ]
        log.info(
            "%d workers on http://%s:%d (threads per session: %s)",
            count,
            host,
            holder.getsockname()[1],
            env.get("PLANS_THREADS", "auto"),
        )
        ready = ready_message(host, holder.getsockname()[1], count, models, grpc_port)
        return Supervisor(count, argv, env, drain_timeout_s, ready).run()
    finally:
        holder.close()
        shutil.rmtree(run_dir, ignore_errors=True)
