"""SIGTERM against a real `plans-serve`: every request begun (from its first byte) is answered, new connections
are refused, and the process exits 0 in time. Requests go over hand-made sockets so that a test can stop an
upload anywhere; answers are checked against the torch model."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import msgpack
import numpy as np
import pytest

from bench import server as bench_server
from service import codec
from service.workers import KILL_AFTER_S
from tests.helpers.net import Upload, free_port
from tests.helpers.reference import torch_reference
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body

DRAIN_TIMEOUT_S = 30.0  # far above the few seconds a drain of answered requests takes on a busy machine
UPLOADS = 6
ENV = {"PLANS_DRAIN_TIMEOUT_S": str(DRAIN_TIMEOUT_S), "PLANS_THREADS": "1"}


def expected(tiny, inputs: dict[str, np.ndarray]) -> np.ndarray:
    return torch_reference(tiny.models["wote"], "learned", dict(inputs, lam=np.ones(1, np.float32)))["fused_scores"]


def test_sigterm_answers_every_begun_upload_refuses_new_connections_and_exits_0(tiny, tmp_path):
    requests = [make_inputs(tiny.configs["wote"], batch=1, seed=300 + i) for i in range(UPLOADS + 1)]
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", ENV) as srv:
        uploads = [Upload(srv.port, msgpack_body(x)) for x in requests]
        for u in uploads[:UPLOADS]:
            u.send(len(u.head) + (len(u.data) - len(u.head)) // 2)  # headers and half the body
        uploads[-1].send(12)  # only the start of the request line: begun too
        kept = httpx.Client(base_url=srv.url, timeout=10)
        assert kept.get("/v1/models").status_code == 200  # a kept-alive connection, idle at SIGTERM
        time.sleep(0.3)  # the bytes have reached the server
        os.kill(srv.proc.pid, signal.SIGTERM)
        sent = time.monotonic()
        time.sleep(0.5)  # the drain has begun: the listening socket is closed
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{srv.url}/v2/health/live", timeout=2)
        try:  # a new request on the old connection: refused, and the connection closed
            late = kept.get("/v1/models")
        except httpx.ConnectError:  # or the server had closed the idle connection already (and listens no more)
            late = None
        for u in uploads:
            u.send()
        answers = [u.response() for u in uploads]
        code = srv.proc.wait(timeout=DRAIN_TIMEOUT_S + 5)
        exited_after = time.monotonic() - sent
        kept.close()
    if late is not None:
        assert late.status_code == 503 and late.headers["retry-after"] == "1" and late.headers["connection"] == "close"
        assert "draining" in late.json()["error"]
    for inputs, (status, _, body) in zip(requests, answers, strict=True):
        assert status == 200, body
        got = codec.decode_outputs(msgpack.unpackb(body)["outputs"])
        np.testing.assert_allclose(got["fused_scores"], expected(tiny, inputs), atol=1e-4)
    assert code == 0, (tmp_path / "serve.log").read_text()[-2000:]
    assert exited_after < DRAIN_TIMEOUT_S / 2, exited_after  # it left once the begun ones were answered, not at the end


def test_an_upload_that_never_ends_gets_a_503_at_the_deadline_and_the_exit_is_0(tiny, tmp_path):
    """Status 0 also says that no worker outlived the drain: the supervisor SIGKILLs one still alive at the
    deadline + KILL_AFTER_S, and a killed worker makes the status 1."""
    env = ENV | {"PLANS_DRAIN_TIMEOUT_S": "0.5"}
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", env) as srv:
        stuck = Upload(srv.port, msgpack_body(make_inputs(tiny.configs["wote"], batch=1, seed=7)))
        stuck.send(len(stuck.head) + 100)  # and nothing more
        time.sleep(0.3)
        os.kill(srv.proc.pid, signal.SIGTERM)
        sent = time.monotonic()
        status, headers, body = stuck.response()
        answered_after = time.monotonic() - sent
        code = srv.proc.wait(timeout=0.5 + KILL_AFTER_S + 30)
    assert status == 503 and headers["retry-after"] == "1" and b"PLANS_DRAIN_TIMEOUT_S" in body
    assert answered_after >= 0.5  # cut at the deadline, not before it
    assert code == 0, (tmp_path / "serve.log").read_text()[-2000:]


def test_sigterm_while_the_workers_still_start_exits_0(tiny, tmp_path):
    """SIGTERM reaching workers that have not started serving (on a busy machine one worker can be ready seconds
    before the other; here neither is, they are still importing) kills them before they could take a connection:
    the supervisor counts that as stopped as asked, not as a failure (it exited 1)."""
    log = tmp_path / "serve.log"
    env = os.environ | bench_server.SERVICE_DEFAULTS | ENV
    env |= {"PLANS_MODEL_DIR": str(tiny.model_dir), "PLANS_MODELS": "wote", "PLANS_GRPC_PORT": str(free_port())}
    argv = [sys.executable, "-m", "service.cli", "--port", str(free_port()), "--workers", "2", "--log-level", "info"]
    with log.open("wb") as out:
        proc = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while "worker 1 started" not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.01)
        assert "Started server process" not in log.read_text()  # no worker has its signal handlers yet
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert code == 0, log.read_text()[-2000:]
