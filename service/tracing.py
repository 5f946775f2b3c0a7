"""OpenTelemetry traces of inference requests, off unless PLANS_TRACE_SAMPLE > 0.

One SERVER span per inference request (HTTP and gRPC alike: `Runtime.serving` opens it), a child of the caller's
span when the request carries a W3C `traceparent` (an HTTP header, or gRPC metadata of the same name), with
children `decode`, `queue`, `compute` and `encode`. Queue and compute happen on the batcher's inference thread:
their spans are written afterwards from the batch's own timestamps. Health, metrics and every other route make no
span. Spans leave in batches over OTLP/HTTP (`OTEL_EXPORTER_OTLP_ENDPOINT`, default http://localhost:4318); sampling
is by trace id at PLANS_TRACE_SAMPLE, and a caller's sampled decision is kept (parent-based).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, nullcontext
from typing import Any

from opentelemetry import trace
from opentelemetry.sdk.resources import Resource
from opentelemetry.sdk.trace import TracerProvider
from opentelemetry.sdk.trace.export import BatchSpanProcessor, SpanExporter
from opentelemetry.sdk.trace.sampling import ParentBased, TraceIdRatioBased
from opentelemetry.trace.propagation.tracecontext import TraceContextTextMapPropagator

PROPAGATOR = TraceContextTextMapPropagator()  # W3C traceparent / tracestate
STAGES = ("decode", "queue", "compute", "encode")


def wall_ns(perf_s: float) -> int:
    """A time.perf_counter() reading as wall-clock nanoseconds (what spans carry)."""
    return time.time_ns() - int((time.perf_counter() - perf_s) * 1e9)


class Tracing:
    """The service's tracer, or none (then every call here costs a branch)."""

    def __init__(self, sample: float, exporter: SpanExporter | None = None, service: str = "plans") -> None:
        self.tracer: trace.Tracer | None = None
        if sample <= 0:
            return
        provider = TracerProvider(
            sampler=ParentBased(TraceIdRatioBased(sample)), resource=Resource.create({"service.name": service})
        )
        if exporter is None:
            from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

            exporter = OTLPSpanExporter()  # OTEL_EXPORTER_OTLP_* settings from the environment
        provider.add_span_processor(BatchSpanProcessor(exporter))
        self.provider = provider
        self.tracer = provider.get_tracer("plans")

    @contextmanager
    def request(self, model: str, protocol: str, carrier: Mapping[str, str]) -> Iterator[trace.Span | None]:
        """The request's server span (None when tracing is off), a child of `carrier`'s traceparent."""
        if self.tracer is None:
            yield None
            return
        parent = PROPAGATOR.extract(dict(carrier))
        attributes = {"plans.model": model, "plans.protocol": protocol}  # one key for HTTP and gRPC alike
        with self.tracer.start_as_current_span(
            f"{protocol} infer {model}", context=parent, kind=trace.SpanKind.SERVER, attributes=attributes
        ) as span:
            yield span

    def stage(self, span: trace.Span | None, name: str) -> Any:
        """A child span of `span` around a block (a no-op context when there is no span, or it was not sampled)."""
        if span is None or self.tracer is None or not span.is_recording():
            return nullcontext()
        return self.tracer.start_as_current_span(name, context=trace.set_span_in_context(span))

    def past(self, span: trace.Span | None, name: str, start_s: float, end_s: float) -> None:
        """A child span of `span` from perf_counter readings already taken (queue and compute)."""
        if span is None or self.tracer is None or not span.is_recording():
            return
        child = self.tracer.start_span(name, context=trace.set_span_in_context(span), start_time=wall_ns(start_s))
        child.end(end_time=wall_ns(end_s))

    def shutdown(self) -> None:
        if self.tracer is not None:
            self.provider.shutdown()
