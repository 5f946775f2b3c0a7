"""Servers under test as subprocesses on free loopback ports: this service (plans-serve) or a peer."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path

import psutil

HOST = "127.0.0.1"
SERVICE_DEFAULTS = {"PLANS_PROVIDERS": "CPUExecutionProvider", "PLANS_MAX_BODY_BYTES": str(1 << 30)}


def free_port() -> int:
    """A port nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


class Server:
    """A server process, its log file and its CPU time; started on enter, stopped on exit (bounded waits)."""

    def __init__(
        self,
        cmd: Sequence[str],
        port: int,
        ready_path: str,
        log: Path,
        env: dict[str, str] | None = None,
        start_timeout_s: float = 180.0,
    ) -> None:
        self.cmd, self.port, self.ready_path, self.log = list(cmd), port, ready_path, Path(log)
        self.env = {**os.environ, **(env or {})}
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}"

    def __enter__(self) -> Server:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log, "wb")
        self.proc = subprocess.Popen(
            self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )
        try:
            self._wait_ready()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"{self.cmd[0]} exited with {self.proc.returncode} before it was ready; see {self.log}"
                )
            try:
                with urllib.request.urlopen(self.url + self.ready_path, timeout=2) as r:
                    if r.status == 200:
                        return
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.2)
        raise TimeoutError(f"{' '.join(self.cmd)} not ready within {self.start_timeout_s} s; see {self.log}")

    def cpu_seconds(self) -> float:
        """User + system CPU of the server and every process it started, so far."""
        total = 0.0
        try:
            root = psutil.Process(self.proc.pid)
            for p in [root, *root.children(recursive=True)]:
                try:
                    t = p.cpu_times()
                    total += t.user + t.system
                except psutil.NoSuchProcess:
                    pass
        except psutil.NoSuchProcess:
            pass
        return total

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, 15)  # its own session: the server and the workers it started
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, 9)
                self.proc.wait(timeout=15)
            except ProcessLookupError:
                pass
        if hasattr(self, "_log"):
            self._log.close()


def service(
    model_dir: Path, models: Sequence[str], log: Path, env: dict[str, str] | None = None, workers: int | None = None
) -> Server:
    """This project's service (plans-serve) on a free port, settings through its `PLANS_*` environment;
    `workers`: its `--workers` (None: plans-serve's own default)."""
    port = free_port()
    settings = {
        **SERVICE_DEFAULTS,
        "PLANS_MODEL_DIR": str(model_dir),
        "PLANS_MODELS": ",".join(models),
        "PLANS_GRPC_PORT": str(free_port()),
        **(env or {}),
    }  # gRPC on a free port too (bench.grpc_load.address)
    cmd = [sys.executable, "-m", "service.cli", "--host", HOST, "--port", str(port), "--log-level", "warning"]
    cmd += [] if workers is None else ["--workers", str(workers)]
    return Server(cmd, port, "/v2/health/ready", log, settings)
