"""Faults: model files missing, truncated or altered at startup of a real `plans-serve`, and readiness only once
every graph is loaded and warm.

An engine failing one batch is in tests/reliability/test_failures.py (over HTTP: only the failing request gets its
500) and tests/service/test_batching.py::test_failing_batch_fails_only_its_requests; startup through the app (not
the CLI) is in tests/service/test_settings_render.py.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time

import httpx
import pytest
import uvicorn

from bench.server import free_port
from model.manifest import write_manifest
from service.app import create_app
from service.engine import Engine
from service.serving import ServingAPI
from tests.helpers.net import free_socket
from tests.helpers.tiny import make_settings

WOTE_GRAPHS = ("style", "learned", "rule", "residual")


def broken_dir(tiny, tmp_path, kind: str):
    """A copy of the wote export with a manifest, then `kind` done to learned.onnx."""
    root = tmp_path / kind
    shutil.copytree(tiny.model_dir / "wote", root / "wote")
    graph = root / "wote" / "learned.onnx"
    if kind != "truncated-no-manifest":
        write_manifest(root / "wote", {"files": [f"{g}.onnx" for g in WOTE_GRAPHS]})
    if kind == "missing":
        graph.unlink()
    elif kind.startswith("truncated"):
        graph.write_bytes(graph.read_bytes()[: graph.stat().st_size // 2])
    else:  # tampered: one byte flipped, same size
        data = bytearray(graph.read_bytes())
        data[len(data) // 2] ^= 0xFF
        graph.write_bytes(bytes(data))
    return root


EXPECTED = {  # kind -> what the one "startup refused:" line says
    "missing": r"wote/learned\.onnx: listed in the manifest but missing",
    "truncated": r"wote/learned\.onnx: \d+ bytes, the manifest says \d+ \(truncated or replaced\)",
    "tampered": r"wote/learned\.onnx: sha256 differs from the manifest \(file altered\)",
    "truncated-no-manifest": r"wote/learned\.onnx: not a loadable ONNX model \(truncated, corrupt or another format\)",
}


def test_plans_serve_refuses_to_start_on_a_missing_truncated_or_altered_graph(tiny, tmp_path):
    procs = {}
    for kind in EXPECTED:
        cmd = [
            sys.executable,
            "-m",
            "service.cli",
            "--port",
            str(free_port()),
            "--models",
            "wote",
            "--model-dir",
            str(broken_dir(tiny, tmp_path, kind)),
        ]
        procs[kind] = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PLANS_PROVIDERS": "CPUExecutionProvider"},
        )
    for kind, proc in procs.items():
        try:
            out, _ = proc.communicate(timeout=90)
        finally:
            proc.kill()
        log = out.decode(errors="replace")
        refused = [line for line in log.splitlines() if "startup refused:" in line]
        assert proc.returncode == 3, (kind, log[-2000:])
        assert refused and re.search(EXPECTED[kind], refused[0]), (kind, refused, log[-2000:])


def test_ready_only_once_every_graph_is_loaded_and_warm(tiny, monkeypatch):
    release, warmed = threading.Event(), []
    setup = ServingAPI.setup
    monkeypatch.setattr(ServingAPI, "setup", lambda api: (release.wait(30), setup(api)))
    run = Engine.run
    monkeypatch.setattr(
        Engine,
        "run",
        lambda self, feeds, outputs=None, wide=False: (warmed.append(self.path.stem), run(self, feeds, outputs, wide))[
            1
        ],
    )
    app = create_app(make_settings(tiny, models=["wote"]))
    sock = free_socket()
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{sock.getsockname()[1]}/v2/health/ready"
    try:
        time.sleep(0.3)
        with pytest.raises(httpx.ConnectError):  # loading: not even listening yet
            httpx.get(url, timeout=2)
        assert not app.state.runtime.ready and warmed == []
        release.set()
        deadline = time.monotonic() + 60
        while (status := ready_status(url)) != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        warm_at_ready = list(warmed)
    finally:
        release.set()
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()
    assert status == 200 and set(warm_at_ready) == set(
        WOTE_GRAPHS
    )  # each graph ran its warm-up (every session) before ready


def ready_status(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.ConnectError:
        return None
