"""Triton's statistics extension over HTTP and gRPC, against what the test sent and against the Prometheus
exposition of `/metrics` (parsed by prometheus_client's own parser), for one process and for `--workers 2`."""

from __future__ import annotations

import time

import httpx
import psutil
import pytest
import tritonclient.grpc as tg
import tritonclient.grpc.service_pb2 as triton_pb2
import tritonclient.http as th
from google.protobuf import json_format
from prometheus_client.parser import text_string_to_metric_families

from bench import server as bench_server
from service import codec
from tests.helpers.grpc_pair import grpc_failure, serve_both, tensors
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import msgpack_body

BATCHES = {1: 3, 2: 2}  # batch size -> requests of it, sent one after another (so each is its own engine call)
WORKERS = 2
FRESH = 16  # requests, each on a new connection: all on one worker has odds 2**-15


def exposition(url: str) -> dict[tuple[str, tuple], float]:
    """Every sample of /metrics: (name, sorted labels) -> value."""
    families = text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=10).text)
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for f in families for s in f.samples}


def sample(samples: dict, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def stats_http(url: str, model: str = "wote") -> dict:
    answer = httpx.get(f"{url}/v2/models/{model}/stats", timeout=10)
    assert answer.status_code == 200, answer.text
    (only,) = answer.json()["model_stats"]
    return only


@pytest.fixture(scope="module")
def pair(tiny):
    with serve_both(tiny) as pair:
        yield pair


@pytest.fixture(scope="module")
def sent(pair, tiny):
    """The traffic of this module: BATCHES over HTTP, one gRPC call, two refusals; (start, end) in Unix ms."""
    http, addr = pair
    client = th.InferenceServerClient(http)
    start = time.time() * 1000
    for batch, count in BATCHES.items():
        for i in range(count):
            client.infer("wote", tensors(th, make_inputs(tiny.configs["wote"], batch=batch, seed=i)))
    tg.InferenceServerClient(addr).infer("wote", tensors(tg, make_inputs(tiny.configs["wote"], batch=1)))
    bad = make_inputs(tiny.configs["wote"], batch=1)
    bad["bev"] = bad["bev"][:, :1]  # one channel: 422
    for _ in range(2):
        with pytest.raises(Exception, match="inputs.bev"):
            client.infer("wote", tensors(th, bad))
    return start, time.time() * 1000


def test_counts_are_what_was_sent_and_what_metrics_expose(pair, sent):
    http, _ = pair
    url = f"http://{http}"
    stats, samples = stats_http(url), exposition(url)
    infer = stats["inference_stats"]
    successes = sum(BATCHES.values()) + 1  # and the gRPC call
    assert infer["success"]["count"] == successes == sample(samples, "plans_request_total", model="wote", status="200")
    assert infer["fail"]["count"] == 2 == sample(samples, "plans_request_total", model="wote", status="422")
    for key, histogram in (
        ("success", "plans_request_duration_seconds"),
        ("queue", "plans_queue_duration_seconds"),
        ("compute_infer", "plans_compute_duration_seconds"),
    ):
        assert infer[key]["count"] == sample(samples, f"{histogram}_count", model="wote"), key
        assert infer[key]["ns"] == pytest.approx(sample(samples, f"{histogram}_sum", model="wote") * 1e9, abs=1), key
    assert infer["compute_input"]["count"] == infer["compute_output"]["count"] == successes
    assert all(infer[key]["ns"] > 0 for key in ("fail", "queue", "compute_input", "compute_infer", "compute_output"))
    assert stats["inference_count"] == sample(samples, "plans_inference_count_total", model="wote")
    assert stats["execution_count"] == sample(samples, "plans_inference_exec_count_total", model="wote")
    start, end = sent
    assert start <= stats["last_inference"] <= end


def test_batch_stats_count_each_engine_call_under_its_size(pair, sent):
    http, _ = pair
    stats = stats_http(f"http://{http}")
    by_size = {b["batch_size"]: b["compute_infer"]["count"] for b in stats["batch_stats"]}
    assert by_size == {1: BATCHES[1] + 1, 2: BATCHES[2]}  # one at a time: every request its own call
    assert sum(by_size.values()) == stats["execution_count"]
    assert sum(size * n for size, n in by_size.items()) == stats["inference_count"]
    engine_ns = sum(b["compute_infer"]["ns"] for b in stats["batch_stats"])
    assert engine_ns == pytest.approx(stats["inference_stats"]["compute_infer"]["ns"], rel=1e-6)  # one call each


def test_grpc_statistics_are_the_http_ones_in_tritons_own_message(pair, sent):
    http, addr = pair
    client = tg.InferenceServerClient(addr)
    got = client.get_inference_statistics("", "")  # every model
    want = httpx.get(f"http://{http}/v2/models/stats", timeout=10).json()
    assert got == json_format.ParseDict(want, triton_pb2.ModelStatisticsResponse())
    assert [m.name for m in got.model_stats] == ["wote", "resworld"]
    assert client.get_inference_statistics("resworld").model_stats[0].inference_stats.success.count == 0


def test_an_unknown_model_or_version_is_not_found_naming_it(pair):
    http, addr = pair
    answer = httpx.get(f"http://{http}/v2/models/nope/stats", timeout=10)
    assert answer.status_code == 404 and "nope" in answer.json()["error"]
    client = tg.InferenceServerClient(addr)
    code, message = grpc_failure(lambda: client.get_inference_statistics("nope"))
    assert code == "NOT_FOUND" and "nope" in message
    code, message = grpc_failure(lambda: client.get_inference_statistics("wote", "2"))
    assert code == "NOT_FOUND" and message.startswith("version:")


def workers_listening(srv: bench_server.Server) -> int:
    children = psutil.Process(srv.proc.pid).children()
    return sum(
        any(c.status == psutil.CONN_LISTEN and c.laddr.port == srv.port for c in p.net_connections("tcp"))
        for p in children
    )


def test_two_workers_answer_the_same_success_count_the_metrics_counted(tiny, tmp_path):
    """The issue's target: across `--workers 2` the success count equals the change in
    plans_request_total{status="200"}, and every worker answers for both (asked on fresh connections)."""
    log = tmp_path / "serve.log"
    with bench_server.service(tiny.model_dir, ["wote"], log, {"PLANS_THREADS": "1"}, workers=WORKERS) as srv:
        deadline = time.monotonic() + 120
        while workers_listening(srv) < WORKERS:
            assert time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.2)
        before = sample(exposition(srv.url), "plans_request_total", model="wote", status="200")
        body = msgpack_body(make_inputs(tiny.configs["wote"], batch=1))
        for _ in range(FRESH):
            answer = httpx.post(
                f"{srv.url}/v1/models/wote/predict", content=body, headers={"Content-Type": codec.MSGPACK}
            )
            assert answer.status_code == 200, answer.text
        after = sample(exposition(srv.url), "plans_request_total", model="wote", status="200")
        answers = [stats_http(srv.url) for _ in range(FRESH)]  # each a new connection: both workers answer
    assert after - before == FRESH
    assert {a["inference_stats"]["success"]["count"] for a in answers} == {after}
    assert {a["execution_count"] for a in answers} == {FRESH}  # one after another: each request its own call
