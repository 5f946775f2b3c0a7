"""Tracing (service/tracing.py) against OpenTelemetry's own in-memory exporter: one server span per inference
request, HTTP and gRPC, the caller's W3C traceparent its parent, decode/queue/compute/encode its children in their
order; probes and metrics make no span; off by default."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
from opentelemetry.trace import SpanKind

from service import runtime as runtime_module
from service.tracing import STAGES, Tracing
from tests.helpers.grpc_pair import serve_both, tensors
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import v2, v2_good

TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
PARENT = f"00-{TRACE_ID}-00f067aa0ba902b7-01"


@pytest.fixture
def traced(tiny, monkeypatch):
    """A real server (HTTP and gRPC) tracing every request into memory: (HTTP host:port, gRPC, exporter, flush)."""
    memory, made = InMemorySpanExporter(), []

    def tracing(sample: float) -> Tracing:
        made.append(Tracing(sample, exporter=memory))
        return made[-1]

    monkeypatch.setattr(runtime_module, "Tracing", tracing)
    with serve_both(tiny, trace_sample=1.0) as (http, grpc):
        yield http, grpc, memory, lambda: made[0].provider.force_flush()


def spans_of(memory: InMemorySpanExporter, trace_id: str) -> list:
    return [s for s in memory.get_finished_spans() if format(s.context.trace_id, "032x") == trace_id]


def check_tree(spans: list, name: str) -> None:
    """One server span named `name`, child of the caller's span; the four stages its children, in order."""
    (server,) = [s for s in spans if s.kind == SpanKind.SERVER]
    assert server.name == name and format(server.parent.span_id, "016x") == "00f067aa0ba902b7"
    children = {s.name: s for s in spans if s.parent is not None and s.parent.span_id == server.context.span_id}
    assert set(children) == set(STAGES)
    ordered = [children[n] for n in STAGES]
    for before, after in zip(ordered, ordered[1:], strict=False):
        assert before.end_time <= after.start_time + 1_000_000  # 1 ms of clock conversion (perf_counter -> wall)
    assert server.start_time <= ordered[0].start_time and ordered[-1].end_time <= server.end_time


def test_an_http_request_is_one_server_span_under_the_callers_with_its_four_stages(traced):
    http, _, memory, flush = traced
    body, headers = v2(v2_good())
    r = httpx.post(f"http://{http}/v2/models/wote/infer", content=body, headers={**headers, "traceparent": PARENT})
    for path in ("/v2/health/ready", "/v2/health/live", "/metrics"):
        assert httpx.get(f"http://{http}{path}").status_code == 200
    flush()
    assert r.status_code == 200
    check_tree(spans_of(memory, TRACE_ID), "http infer wote")
    assert len(memory.get_finished_spans()) == 1 + len(STAGES)  # the probes and /metrics made none


def test_a_grpc_call_carries_its_traceparent_in_metadata(traced, tiny):
    _, grpc, memory, flush = traced
    client = tg.InferenceServerClient(grpc)
    arrays = make_inputs(tiny.configs["wote"], batch=1)
    result = client.infer("wote", tensors(tg, arrays), headers={"traceparent": PARENT})
    flush()
    assert np.asarray(result.as_numpy("fused_scores")).shape == (1, arrays["anchors"].shape[1])
    check_tree(spans_of(memory, TRACE_ID), "grpc infer wote")


def test_tracing_is_off_by_default(tiny):
    from service.settings import Settings

    assert Settings().trace_sample == 0 and Tracing(0.0).tracer is None
    tracing = Tracing(0.0)
    with tracing.request("wote", "http", {"traceparent": PARENT}) as span, tracing.stage(span, "decode"):
        tracing.past(span, "queue", 0.0, 1.0)
    assert span is None
