"""`plans-serve --workers 2`: one port, regions registered through one connection and used on many (which land
on both workers), metrics and /v1/stats merged across the workers, unregister seen by all, and SIGTERM to the
supervisor drains every worker (uploads in progress answered) and exits 0.
The references: the torch model for the answers, the count of requests the test made for the metrics."""

from __future__ import annotations

import os
import signal
import time
from multiprocessing import shared_memory

import httpx
import msgpack
import numpy as np
import psutil
from prometheus_client.parser import text_string_to_metric_families

from bench import server as bench_server
from service import codec
from service.stats import FLUSH_S
from tests.helpers.net import Upload
from tests.helpers.reference import torch_reference
from tests.helpers.shm import WORKERS_SHM_ENV, put, unique
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body

WORKERS = 2
FRESH = 16  # requests, each on a new connection: all on one worker has odds 2**-15
ENV = WORKERS_SHM_ENV


def workers_listening(srv: bench_server.Server) -> int:
    """How many of the supervisor's children listen on the server's port."""
    children = psutil.Process(srv.proc.pid).children()
    return sum(
        any(c.status == psutil.CONN_LISTEN and c.laddr.port == srv.port for c in p.net_connections("tcp"))
        for p in children
    )


def fresh_post(url: str, body: bytes) -> httpx.Response:
    """A POST on a connection of its own (a new client each time)."""
    return httpx.post(url, content=body, headers={"Content-Type": codec.MSGPACK}, timeout=30)


def wote_requests(url: str) -> float:
    families = text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=10).text)
    return sum(
        s.value
        for f in families
        for s in f.samples
        if s.name == "plans_request_total" and s.labels == {"model": "wote", "status": "200"}
    )


def test_two_workers_share_regions_metrics_and_stats_and_drain_to_0(tiny, tmp_path):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=70)
    want = torch_reference(tiny.models["wote"], "learned", dict(inputs, lam=np.ones(1, np.float32)))["fused_scores"]
    memory = shared_memory.SharedMemory(unique("workers"), create=True, size=1 << 20)
    log = tmp_path / "serve.log"
    try:
        with bench_server.service(tiny.model_dir, ["wote"], log, ENV, workers=WORKERS) as srv:
            deadline = time.monotonic() + 120
            while workers_listening(srv) < WORKERS:
                assert time.monotonic() < deadline, log.read_text()[-2000:]
                time.sleep(0.2)
            url = f"{srv.url}/v1/models/wote/predict"
            r = httpx.post(
                f"{srv.url}/v2/systemsharedmemory/region/{memory.name}/register",
                json={"key": "/" + memory.name, "byte_size": memory.size},
                timeout=10,
            )
            assert r.status_code == 200, r.text
            body = msgpack.packb({"inputs": put(memory, inputs)}, use_bin_type=True)
            answers = [fresh_post(url, body) for _ in range(FRESH)]
            for a in answers:
                assert a.status_code == 200, a.text
                got = codec.decode_outputs(msgpack.unpackb(a.content)["outputs"])
                np.testing.assert_allclose(got["fused_scores"], want, atol=1e-4)
            time.sleep(3 * FLUSH_S)  # every worker has written its window
            stats = httpx.get(f"{srv.url}/v1/stats", timeout=10).json()["wote"]
            assert stats["requests"] == FRESH and stats["workers"] == WORKERS, stats
            assert wote_requests(srv.url) == FRESH
            r = httpx.post(f"{srv.url}/v2/systemsharedmemory/region/{memory.name}/unregister", timeout=10)
            assert r.status_code == 200, r.text
            gone = [fresh_post(url, body) for _ in range(8)]
            assert all(g.status_code == 400 and "no shared-memory region" in g.json()["error"] for g in gone)
            uploads = [Upload(srv.port, msgpack_body(inputs)) for _ in range(4)]  # on either worker
            for u in uploads:
                u.send(len(u.head) + 100)
            time.sleep(0.3)
            os.kill(srv.proc.pid, signal.SIGTERM)  # to the supervisor only: it passes it on
            time.sleep(0.5)
            for u in uploads:
                u.send()
            answered = [u.response() for u in uploads]
            code = srv.proc.wait(timeout=20)
        assert [status for status, _, _ in answered] == [200] * len(uploads)
        assert code == 0, log.read_text()[-2000:]
    finally:
        memory.close()
        memory.unlink()
