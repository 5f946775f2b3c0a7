"""Startup on this machine: the default providers are those that can run here, so a real `plans-serve` prints no
ONNX Runtime error; CUDA asked for where there is none is one warning line; a refused startup is one line and
exit 3; no settings error echoes the token; a script without its argument prints a usage line."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper

from service import engine
from tests.helpers.net import free_socket
from tests.helpers.tiny import ROOT

ORT_NOISE = ("EP Error", "Failed to load library", "Failed to create", "Traceback")


def test_the_probe_graph_is_the_identity_graph_onnx_builds():
    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])],
        "probe",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)
    onnx.checker.check_model(model)
    assert model.SerializeToString() == engine.PROBE_GRAPH


def test_default_providers_are_those_onnx_runtime_really_runs_here():
    runs = [
        p
        for p in engine.DEFAULT_PROVIDERS
        if p in ort.get_available_providers()
        and p in ort.InferenceSession(engine.PROBE_GRAPH, providers=[p]).get_providers()
    ]  # ORT's own answer
    assert engine.usable_providers() == runs and runs[-1] == engine.CPU


def serve_until_ready(model_dir, env: dict[str, str], timeout_s: float = 120.0) -> str:
    """Start a real `plans-serve`, wait for readiness, stop it; its whole log."""
    sock = free_socket()
    port = sock.getsockname()[1]
    sock.close()
    cmd = [sys.executable, "-m", "service.cli", "--port", str(port), "--model-dir", str(model_dir)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        assert proc.poll() is None, "plans-serve exited"
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    return out.decode(errors="replace")


def clean_env(**extra: str) -> dict[str, str]:
    """This environment without PLANS_* settings, gRPC off (its fixed port may be taken), plus `extra`."""
    return {**{k: v for k, v in os.environ.items() if not k.startswith("PLANS_")}, "PLANS_GRPC_PORT": "0", **extra}


def test_a_default_startup_prints_no_onnx_runtime_error_and_names_the_provider(tiny):
    log = serve_until_ready(tiny.model_dir, clean_env())
    assert not [line for line in log.splitlines() if any(n in line for n in ORT_NOISE)], log[-3000:]
    usable = engine.usable_providers()
    assert f"graphs style, learned, rule, residual on {usable[0]}" in log, log[-3000:]


def test_cuda_asked_for_where_it_cannot_run_is_one_warning_line(tiny):
    log = serve_until_ready(tiny.model_dir, clean_env(PLANS_PROVIDERS="CUDAExecutionProvider,CPUExecutionProvider"))
    assert not [line for line in log.splitlines() if any(n in line for n in ORT_NOISE)], log[-3000:]
    warnings = [line for line in log.splitlines() if "not usable on this machine" in line]
    assert len(warnings) == (0 if engine.creatable(engine.CUDA) else 1), log[-3000:]


def test_a_refused_startup_is_one_line_and_exit_3(tmp_path):
    cmd = [sys.executable, "-m", "service.cli", "--port", "0", "--models", "wote", "--model-dir", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=clean_env(), timeout=120)
    errors = [line for line in (done.stdout + done.stderr).splitlines() if "ERROR" in line or "Traceback" in line]
    assert done.returncode == 3 and len(errors) == 1 and "startup refused: " in errors[0], done.stderr


def test_no_settings_error_echoes_the_token():
    token = "short-s3cret"  # under 16 characters: refused
    done = subprocess.run(
        [sys.executable, "-m", "service.cli"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=clean_env(PLANS_API_TOKEN=token),
        timeout=60,
    )
    out = done.stdout + done.stderr
    assert done.returncode != 0 and "PLANS_API_TOKEN must be at least 16 characters" in out and token not in out, out
    assert len(out.strip().splitlines()) == 1, out
