"""SIGTERM under load against a real `plans-serve`: admitted requests finish, new ones get 503, exit 0 in time."""
from __future__ import annotations

import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import msgpack
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from bench import server as bench_server
from service import codec
from service.engine import Engine
from tests.service.conftest import make_inputs, msgpack_body
from tests.service.test_batching import direct

DRAIN_TIMEOUT_S = 5.0
IN_FLIGHT = 8
ENV = {"PLANS_MAX_QUEUE_DELAY_MS": "1000", "PLANS_MAX_BATCH_SIZE": "32", "PLANS_DRAIN_TIMEOUT_S": str(DRAIN_TIMEOUT_S), "PLANS_THREADS": "1"}


def predict(url: str, inputs: dict[str, np.ndarray]) -> httpx.Response:
    return httpx.post(f"{url}/v1/models/wote/predict", content=msgpack_body(inputs), headers={"Content-Type": codec.MSGPACK}, timeout=10)


def inflight(url: str) -> float:
    families = text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=5).text)
    return sum(s.value for f in families for s in f.samples if s.name == "plans_inflight_requests" and s.labels.get("model") == "wote")


def wait_for(condition, limit_s: float = 10.0) -> None:
    deadline = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


def test_sigterm_finishes_admitted_requests_refuses_new_ones_and_exits_0(tiny, tmp_path):
    requests = [make_inputs(tiny.configs["wote"], batch=1, seed=300 + i) for i in range(IN_FLIGHT)]
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", ENV) as srv, ThreadPoolExecutor(IN_FLIGHT) as pool:
        admitted = [pool.submit(predict, srv.url, x) for x in requests]
        wait_for(lambda: inflight(srv.url) == IN_FLIGHT)  # all queued: the 1 s batch window is still open
        os.kill(srv.proc.pid, signal.SIGTERM)
        sent = time.monotonic()
        time.sleep(0.05)  # the handler runs between two bytecodes of the server's main thread
        late = predict(srv.url, requests[0])
        ready = httpx.get(f"{srv.url}/v2/health/ready", timeout=5)
        live = httpx.get(f"{srv.url}/v2/health/live", timeout=5)
        answers = [f.result(timeout=15) for f in admitted]
        code = srv.proc.wait(timeout=DRAIN_TIMEOUT_S + 5)
        exited_after = time.monotonic() - sent
    assert late.status_code == 503 and late.headers["retry-after"] == "1" and "draining" in late.json()["error"]
    assert ready.status_code == 503 and live.status_code == 200
    engines = {g: Engine(tiny.model_dir / "wote" / f"{g}.onnx", warmup=False) for g in ("style", "learned")}
    for inputs, r in zip(requests, answers):
        assert r.status_code == 200, r.text
        got = codec.decode_outputs(msgpack.unpackb(r.content)["outputs"])
        np.testing.assert_allclose(got["fused_scores"], direct(engines, inputs, "learned", 1.0)["fused_scores"], atol=1e-5)
    assert code == 0, (tmp_path / "serve.log").read_text()[-2000:]
    assert exited_after < DRAIN_TIMEOUT_S, exited_after  # it left as soon as the admitted ones were answered


def test_past_the_drain_timeout_it_exits_0_anyway(tiny, tmp_path):
    env = ENV | {"PLANS_DRAIN_TIMEOUT_S": "0.3", "PLANS_REQUEST_TIMEOUT_S": "30"}
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", env) as srv, ThreadPoolExecutor(2) as pool:
        stuck = [pool.submit(predict, srv.url, make_inputs(tiny.configs["wote"], batch=1, seed=s)) for s in (1, 2)]
        wait_for(lambda: inflight(srv.url) == 2)
        os.kill(srv.proc.pid, signal.SIGTERM)
        sent = time.monotonic()
        code = srv.proc.wait(timeout=10)
        exited_after = time.monotonic() - sent
        outcomes = [f.exception(timeout=10) or f.result().status_code for f in stuck]
    assert code == 0 and exited_after < 0.3 + 1.0 + 1.0  # the drain timeout, uvicorn's 1 s grace, slack
    assert all(o == 200 or isinstance(o, httpx.HTTPError) for o in outcomes), outcomes  # answered, or cut: never hung
