"""Faults: an engine failing one batch over HTTP, model files missing, truncated or altered at startup of a real
`plans-serve`, and readiness only once every graph is loaded and warm.

The batcher-level twin of the first (a failing batch fails only its own requests, the next batch runs) is
tests/service/test_batching.py::test_failing_batch_fails_only_its_requests; startup through the app (not the
CLI) is in tests/service/test_settings_render.py.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from bench.server import free_port
from export.manifest import write_manifest
from service import runtime as runtime_module
from service.app import create_app
from service.engine import Engine
from tests.service.conftest import free_socket, make_inputs, make_settings, outputs_of, post
from tests.service.test_batching import direct

WOTE_GRAPHS = ("style", "learned", "rule", "residual")


def test_engine_failure_fails_only_its_batch_with_503_and_the_next_batch_succeeds(tiny):
    settings = make_settings(tiny, models=["wote"], max_queue_delay_ms=500.0, max_batch_size=16)
    requests = [make_inputs(tiny.configs["wote"], batch=1, seed=400 + i) for i in range(3)]
    with TestClient(create_app(settings)) as client:
        engine = client.app.state.runtime.models["wote"].api.engines["learned"]
        real, calls = engine.run, []

        def failing_once(feeds, outputs=None):
            calls.append(len(feeds["ego"]))
            if len(calls) == 1:
                raise RuntimeError("injected engine fault")
            return real(feeds, outputs)

        engine.run = failing_once
        with ThreadPoolExecutor(3) as pool:  # three requests inside one 500 ms window: one batch
            failed = list(pool.map(lambda x: post(client, "wote", x), requests))
        after = post(client, "wote", requests[0])
    assert calls[0] == 3  # the three shared the failing engine call
    for r in failed:
        assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
        assert "inference failed for this batch" in r.json()["error"] and "injected engine fault" in r.json()["error"]
    engines = {g: Engine(tiny.model_dir / "wote" / f"{g}.onnx", warmup=False) for g in ("style", "learned")}
    np.testing.assert_allclose(outputs_of(after)["fused_scores"], direct(engines, requests[0], "learned", 1.0)["fused_scores"], atol=1e-5)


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
        cmd = [sys.executable, "-m", "service.cli", "--port", str(free_port()), "--models", "wote", "--model-dir", str(broken_dir(tiny, tmp_path, kind))]
        procs[kind] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "PLANS_PROVIDERS": "CPUExecutionProvider"})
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
    setup = runtime_module.ModelAPI.setup
    monkeypatch.setattr(runtime_module.ModelAPI, "setup", lambda api: (release.wait(30), setup(api)))
    run = Engine.run
    monkeypatch.setattr(Engine, "run", lambda self, feeds, outputs=None: (warmed.append(self.path.stem), run(self, feeds, outputs))[1])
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
    assert status == 200 and sorted(warm_at_ready) == sorted(WOTE_GRAPHS)  # each graph ran its warm-up before ready


def ready_status(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.ConnectError:
        return None
