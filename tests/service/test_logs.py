"""plans-serve's log: with PLANS_LOG_FORMAT=json every line a `--workers 2` run writes (startup, access, 499, drain,
uvicorn's, the supervisor's) is one JSON object with the documented fields; text stays the default; either way the
supervisor says one ready line once every worker is warm."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg

from bench import server as bench_server
from service.logs import JsonFormatter
from tests.helpers.grpc_pair import tensors
from tests.helpers.net import HOST, Upload, free_port
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body

FIELDS = {"time", "level", "logger", "message", "pid"}
ACCESS_FIELDS = {"request_id", "model", "protocol", "status", "queue_ms", "compute_ms"}


def test_a_record_becomes_one_object_with_its_extra_fields_and_traceback_as_a_string():
    try:
        raise ValueError("boom")
    except ValueError:
        record = logging.getLogger("plans.x").makeRecord(
            "plans.x", logging.ERROR, "f.py", 1, "failed %d", (3,), sys.exc_info(), extra={"model": "wote"}
        )
    line = JsonFormatter().format(record)
    out = json.loads(line)
    assert "\n" not in line  # one line, whatever the traceback
    assert out["message"] == "failed 3" and out["level"] == "ERROR" and out["logger"] == "plans.x"
    assert out["pid"] == os.getpid() and out["model"] == "wote"
    assert "ValueError: boom" in out["exc_info"] and "Traceback" in out["exc_info"]
    when = datetime.fromisoformat(out["time"])
    assert when.utcoffset().total_seconds() == 0 and abs(when.timestamp() - record.created) < 1e-3


def v2_json(inputs: dict[str, np.ndarray], request_id: str | None, parameters: dict | None = None) -> bytes:
    body: dict = {
        "inputs": [
            {"name": k, "shape": list(v.shape), "datatype": "FP32" if v.dtype == np.float32 else "UINT8",
             "data": v.ravel().tolist()}
            for k, v in inputs.items()
        ],
        "parameters": parameters or {},
    }  # fmt: skip
    if request_id is not None:
        body["id"] = request_id
    return json.dumps(body).encode()


def start(tiny, log: Path, env: dict[str, str]) -> tuple[subprocess.Popen, int, int]:
    """`plans-serve --workers 2` (wote only, gRPC on), stdout and stderr both into `log`; (process, HTTP, gRPC port)."""
    port, grpc_port = free_port(), free_port()
    env = os.environ | bench_server.SERVICE_DEFAULTS | env
    env |= {"PLANS_MODEL_DIR": str(tiny.model_dir), "PLANS_MODELS": "wote", "PLANS_GRPC_PORT": str(grpc_port)}
    env |= {"PLANS_THREADS": "1"}
    argv = [sys.executable, "-m", "service.cli", "--host", HOST, "--port", str(port), "--workers", "2"]
    with log.open("wb") as out:
        proc = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, port, grpc_port


def wait_for(log: Path, proc: subprocess.Popen, text: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text():
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
        time.sleep(0.05)


def stop(proc: subprocess.Popen) -> int:
    """SIGTERM (the drain), then the exit status; SIGKILL for the whole group if it outstays."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def drive(tiny, port: int, grpc_port: int) -> None:
    """A V2 request with an id, one without over gRPC, a 400, and a client gone mid-upload (499)."""
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=5)
    url = f"http://{HOST}:{port}"
    ok = httpx.post(f"{url}/v2/models/wote/infer", content=v2_json(inputs, "req-7"), timeout=30)
    assert ok.status_code == 200, ok.text
    bad = httpx.post(f"{url}/v2/models/wote/infer", content=v2_json(inputs, "req-8", {"lam": 1.0}), timeout=30)
    assert bad.status_code == 400, bad.text
    with tg.InferenceServerClient(f"{HOST}:{grpc_port}") as client:
        client.infer("wote", tensors(tg, inputs), request_id="g-1")
    gone = Upload(port, msgpack_body(inputs))
    gone.send(len(gone.head) + 100)  # headers and the start of the body, then the client leaves
    time.sleep(0.3)
    gone.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    gone.sock.close()
    assert httpx.get(f"{url}/v2/health/live", timeout=10).status_code == 200


def access_line(lines: list[dict], **match: object) -> dict:
    found = [r for r in lines if r["logger"] == "plans.access" and all(r.get(k) == v for k, v in match.items())]
    assert len(found) == 1, (match, [r for r in lines if r["logger"] == "plans.access"])
    return found[0]


def test_every_line_of_a_two_worker_run_in_json_parses_with_its_fields(tiny, tmp_path):
    log = tmp_path / "serve.log"
    proc, port, grpc_port = start(tiny, log, {"PLANS_LOG_FORMAT": "json"})
    try:
        wait_for(log, proc, '"ready on http://')
        drive(tiny, port, grpc_port)
        time.sleep(0.5)  # the 499's line is written once the server has read the disconnect
    finally:
        code = stop(proc)
    assert code == 0, log.read_text()[-3000:]
    text = log.read_text()
    lines = [json.loads(line) for line in text.splitlines()]  # every line: one JSON object, or this fails
    assert lines and all(isinstance(r, dict) and FIELDS <= r.keys() for r in lines), text[-3000:]
    assert all(datetime.fromisoformat(r["time"]).utcoffset().total_seconds() == 0 for r in lines)
    workers = {r["pid"] for r in lines if r["logger"] == "uvicorn.error" and "Started server process" in r["message"]}
    assert len(workers) == 2 and proc.pid not in workers
    assert {r["pid"] for r in lines if r["logger"] == "plans.workers"} == {proc.pid}  # the supervisor's own lines
    ok = access_line(lines, request_id="req-7")
    assert ok["status"] == 200 and ok["protocol"] == "http" and ok["model"] == "wote" and ok["pid"] in workers
    assert ok["queue_ms"] >= 0 and ok["compute_ms"] > 0
    bad = access_line(lines, request_id="req-8")
    assert bad["status"] == 400 and bad["protocol"] == "http" and bad["compute_ms"] is None
    grpc = access_line(lines, request_id="g-1")
    assert grpc["protocol"] == "grpc" and grpc["status"] == 200 and grpc["compute_ms"] > 0
    gone = access_line(lines, status=499)
    assert gone["request_id"] is None and "went away" in gone["message"] and ACCESS_FIELDS <= gone.keys()
    served = [r for r in lines if r["logger"] == "uvicorn.access"]
    assert {"method", "path", "status"} <= served[0].keys() and any(r["status"] == 200 for r in served)
    drained = {r["pid"] for r in lines if r["message"].startswith("SIGTERM: stopped listening")}
    assert drained == workers


def test_text_is_the_default_and_the_ready_line_comes_once_after_every_worker_is_warm(tiny, tmp_path):
    log = tmp_path / "serve.log"
    proc, port, grpc_port = start(tiny, log, {})
    body = v2_json(make_inputs(tiny.configs["wote"], batch=1), "t-1")
    try:
        wait_for(log, proc, "ready on http://")
        assert httpx.post(f"http://{HOST}:{port}/v2/models/wote/infer", content=body, timeout=30).status_code == 200
        time.sleep(0.3)
    finally:
        code = stop(proc)
    assert code == 0
    lines = log.read_text().splitlines()
    assert not any(line.startswith("{") for line in lines)
    ready = [n for n, line in enumerate(lines) if "ready on http://" in line]
    assert len(ready) == 1
    said = f"INFO plans.workers: ready on http://{HOST}:{port} (gRPC {HOST}:{grpc_port}): 2 workers, models wote"
    assert lines[ready[0]].endswith(said)
    warm = [n for n, line in enumerate(lines) if "Application startup complete" in line]
    assert len(warm) == 2 and max(warm) < ready[0]  # both workers had loaded and warmed their models
    assert any("INFO plans.access: wote http 200 id=t-1 queue " in line for line in lines)


def start_with(settings: dict[str, str]) -> subprocess.CompletedProcess:
    """plans-serve started with these settings on top of the environment, expected to stop at once."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "--port", str(free_port())],
        env=os.environ | settings,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_an_unknown_log_format_stops_startup_naming_the_setting(tmp_path):
    done = start_with({"PLANS_LOG_FORMAT": "yaml"})
    assert done.returncode != 0 and "invalid setting log_format" in done.stderr and "'json'" in done.stderr


@pytest.mark.parametrize("log_format", ["text", "json"])
def test_a_bad_setting_is_refused_in_the_chosen_format(log_format):
    done = start_with({"PLANS_LOG_FORMAT": log_format, "PLANS_QUEUE_LIMIT": "0"})
    assert done.returncode != 0
    (line,) = done.stderr.strip().splitlines()
    message = json.loads(line)["message"] if log_format == "json" else line
    assert message.startswith("plans-serve: invalid setting queue_limit: ")
