"""What the app holds while it runs: settings, per-model API and batcher, metrics, readiness."""

from __future__ import annotations

import asyncio
import gc
import logging
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from service.batching import Batcher, BatchLimits
from service.decode_pool import DecodePool
from service.errors import CLIENT_GONE, ApiError, Disconnected, overloaded
from service.logs import access
from service.metrics import Metrics
from service.protocol.request import Request
from service.serving import Arrays, ServingAPI, serving_api
from service.settings import Settings
from service.shm import Hold, Lease, Registry
from service.statistics import Statistics
from service.tracing import Tracing

log = logging.getLogger("plans.runtime")


@dataclass
class Served:
    """One model as served: its seam and its batcher."""

    api: ServingAPI
    batcher: Batcher


@dataclass
class Outcome:
    """What a route reports for its request's metrics; filled in as the request goes."""

    queue_s: float | None = None
    compute_s: float | None = None
    input_s: float = 0.0  # ServingAPI.decode and encode: Triton's compute input and output (service.statistics)
    output_s: float = 0.0
    started: float = field(default_factory=time.perf_counter)
    protocol: str = "http"  # for the access line (service.logs.access), with the request's V2 id when it has one
    request_id: str | None = None
    span: Any = None  # the request's server span (service.tracing), None when tracing is off

    @property
    def total_s(self) -> float:
        return time.perf_counter() - self.started

    def timing(self) -> dict[str, float]:
        """The response's `timing` map, in milliseconds."""
        return {
            "queue_ms": round((self.queue_s or 0.0) * 1e3, 3),
            "compute_ms": round((self.compute_s or 0.0) * 1e3, 3),
            "total_ms": round(self.total_s * 1e3, 3),
        }

    def server_timing(self) -> str:
        t = self.timing()
        return f"queue;dur={t['queue_ms']}, compute;dur={t['compute_ms']}, total;dur={t['total_ms']}"


class Runtime:
    """Loads every model once, batches their requests, and keeps the metrics."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.metrics = Metrics(settings.models, settings.stats_window_s, settings.run_dir)
        self.statistics = Statistics(self.metrics)  # Triton's statistics extension, read from the metrics
        self.models: dict[str, Served] = {}
        self.ready = False
        self.shm = Registry.from_settings(settings) if settings.shared_memory else None  # regions, by name
        self.active = 0  # inference requests in this process now (HTTP and gRPC), counted by `track`
        self.tracing = Tracing(settings.trace_sample)
        alone = self.alone if settings.inline_alone else None
        self.decoder = DecodePool(settings.decode_offload_bytes, settings.decode_threads, alone)  # large: off the loop

    async def start(self) -> None:
        """Load and warm the engines (in a thread: the loop keeps answering health checks), then go ready."""
        limits = BatchLimits.from_settings(self.settings)
        for name in self.settings.models:
            api = serving_api(name, self.settings)
            await asyncio.to_thread(api.setup)
            observe = self.statistics.observer(name, self.metrics.batch_observer(name))
            gauge = self.metrics.queued.labels(name).set
            batcher = Batcher(api, limits, observe, gauge, self.alone if self.settings.inline_alone else None)
            batcher.start()
            self.models[name] = Served(api, batcher)
        # what startup built (modules, graphs, sessions) lives as long as the process: frozen out of the collector's
        # reach, a full collection walks only what requests allocated since. Before, each one walked it all and held
        # the event loop 60-110 ms on a slow 2-core machine (seen as loop stalls under a burst of connections)
        gc.collect()
        gc.freeze()
        self.ready = True
        s = self.settings
        log.info(
            "ready: models %s, provider %s, threads %s, spinning %s, max_batch_size %d, max_queue_delay_ms %g",
            ", ".join(self.models),
            self.provider,
            s.threads or "auto",
            s.spin,
            s.max_batch_size,
            s.max_queue_delay_ms,
        )

    async def stop(self) -> None:
        self.ready = False
        for served in self.models.values():
            await served.batcher.stop()
        if self.shm is not None:
            self.shm.close()
        self.tracing.shutdown()  # the spans still batched leave now

    def alone(self) -> bool:
        """Whether one inference request at most is in this process (the one asking)."""
        return self.active <= 1

    def lease(self) -> Lease:
        """What a request holds on the shared-memory regions it names, until its response is built."""
        return Lease(self.shm)

    @property
    def provider(self) -> str:
        return ", ".join(sorted({m.api.provider for m in self.models.values()}))

    def queue_full(self, model: str) -> bool:
        """Whether `model`'s queue is full of jobs no request could displace (read before a body is: admission
        refuses early)."""
        served = self.models.get(model)
        return served is not None and served.batcher.full()

    def served(self, model: str) -> Served:
        """The served model named in the path: 404 if unknown, 503 while loading."""
        if model not in self.settings.models:
            raise ApiError(404, f"model: unknown model {model!r}; this server serves {', '.join(self.settings.models)}")
        if model not in self.models or not self.ready:
            raise overloaded(f"model: {model} is still loading")
        return self.models[model]

    async def infer(self, served: Served, request: Request, outcome: Outcome, hold: Hold) -> tuple[Arrays, int]:
        """decode -> queue -> predict -> encode, the one pipeline of every protocol: the outputs the request asked
        for (in its output dtype) and its own rows. `hold` (the request's shared-memory lease) lasts while a batch
        still reads the job."""
        if request.id is not None:
            outcome.request_id = str(request.id)
        started = time.perf_counter()
        job = served.api.decode(request)
        outcome.input_s = time.perf_counter() - started
        job.hold = hold
        answer = await served.batcher.submit(job)
        outcome.queue_s, outcome.compute_s = answer.queue_s, answer.compute_s
        self.tracing.past(outcome.span, "queue", answer.started - answer.queue_s, answer.started)
        self.tracing.past(outcome.span, "compute", answer.started, answer.started + answer.compute_s)
        started = time.perf_counter()
        arrays = served.api.encode(answer.arrays, request.params)
        outcome.output_s = time.perf_counter() - started
        return arrays, answer.samples

    @contextmanager
    def serving(
        self, model: str, protocol: str = "http", carrier: Mapping[str, str] | None = None
    ) -> Iterator[tuple[Outcome, Hold]]:
        """One inference request, HTTP or gRPC: traced (a server span, child of `carrier`'s traceparent, when
        tracing is on), counted by `track`, holding its shared-memory lease (`Hold`) until neither the request nor a
        batch still running its job needs it (past a 504 or a client gone away)."""
        with self.tracing.request(model, protocol, carrier or {}) as span, self.track(model) as outcome:
            outcome.span, outcome.protocol = span, protocol
            hold = Hold(self.lease())
            try:
                yield outcome, hold
            finally:
                hold.release()

    @contextmanager
    def track(self, model: str) -> Iterator[Outcome]:
        """Count the request under its status (200, the ApiError's, or 499 for a client gone away: logged in one
        line), with latencies when it ran."""
        label = model if model in self.metrics.windows else "_unknown"
        gauge = self.metrics.inflight.labels(label)
        gauge.inc()
        self.active += 1
        outcome = Outcome()
        try:
            yield outcome
        except ApiError as exc:
            self.metrics.request_done(label, exc.status, outcome.total_s)
            self.statistics.failed(label, outcome.total_s)
            if outcome.request_id is None and exc.request_id is not None:
                outcome.request_id = str(exc.request_id)
            access(label, exc.status, outcome)
            raise
        except Disconnected as exc:
            self.metrics.request_done(label, CLIENT_GONE, outcome.total_s)
            self.statistics.failed(label, outcome.total_s)
            access(label, CLIENT_GONE, outcome, str(exc))
            raise
        else:
            self.metrics.request_done(label, 200, outcome.total_s, outcome.queue_s, outcome.compute_s)
            self.statistics.succeeded(label, outcome.input_s, outcome.output_s)
            access(label, 200, outcome)
        finally:
            gauge.dec()
            self.active -= 1
