"""What the app holds while it runs: settings, per-model API and batcher, metrics, readiness."""
from __future__ import annotations

import asyncio
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from service.batching import Answer, Batcher, BatchLimits
from service.errors import ApiError, overloaded
from service.metrics import Metrics
from service.model_api import ModelAPI, Params
from service.settings import Settings
from service.shm import Lease, Registry

log = logging.getLogger("plans.runtime")


@dataclass
class Served:
    """One model as served: its seam and its batcher."""

    api: ModelAPI
    batcher: Batcher


@dataclass
class Outcome:
    """What a route reports for its request's metrics; filled in as the request goes."""

    queue_s: float | None = None
    compute_s: float | None = None
    started: float = field(default_factory=time.perf_counter)

    @property
    def total_s(self) -> float:
        return time.perf_counter() - self.started

    def timing(self) -> dict[str, float]:
        """The response's `timing` map, in milliseconds."""
        return {"queue_ms": round((self.queue_s or 0.0) * 1e3, 3), "compute_ms": round((self.compute_s or 0.0) * 1e3, 3), "total_ms": round(self.total_s * 1e3, 3)}

    def server_timing(self) -> str:
        t = self.timing()
        return f"queue;dur={t['queue_ms']}, compute;dur={t['compute_ms']}, total;dur={t['total_ms']}"


class Runtime:
    """Loads every model once, batches their requests, and keeps the metrics."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.metrics = Metrics(settings.models, settings.stats_window_s)
        self.models: dict[str, Served] = {}
        self.ready = False
        self.shm = Registry() if settings.shared_memory else None  # system shared-memory regions, by name

    async def start(self) -> None:
        """Load and warm the engines (in a thread: the loop keeps answering health checks), then go ready."""
        limits = BatchLimits.from_settings(self.settings)
        for name in self.settings.models:
            api = ModelAPI(name, self.settings)
            await asyncio.to_thread(api.setup)
            batcher = Batcher(api, limits, self.metrics.batch_observer(name))
            batcher.start()
            self.models[name] = Served(api, batcher)
        self.ready = True
        s = self.settings
        log.info("ready: models %s, provider %s, threads %s, max_batch_size %d, max_queue_delay_ms %g",
                 ", ".join(self.models), self.provider, s.threads or "auto", s.max_batch_size, s.max_queue_delay_ms)

    async def stop(self) -> None:
        self.ready = False
        for served in self.models.values():
            await served.batcher.stop()
        if self.shm is not None:
            self.shm.close()

    def lease(self) -> Lease:
        """What a request holds on the shared-memory regions it names, until its response is built."""
        return Lease(self.shm)

    @property
    def provider(self) -> str:
        return ", ".join(sorted({m.api.provider for m in self.models.values()}))

    def served(self, model: str) -> Served:
        """The served model named in the path: 404 if unknown, 503 while loading."""
        if model not in self.settings.models:
            raise ApiError(404, f"model: unknown model {model!r}; this server serves {', '.join(self.settings.models)}")
        if model not in self.models or not self.ready:
            raise overloaded(f"model: {model} is still loading")
        return self.models[model]

    async def infer(self, served: Served, arrays: dict[str, np.ndarray], parameters: object, outcome: Outcome, outputs: tuple[str, ...] | None = None) -> tuple[Params, Answer]:
        """Decode, queue, answer: the part of a request that v1, v2 and render share."""
        params = served.api.parse_parameters(parameters)
        if outputs is not None:
            params = Params(params.cost_source, params.lam, outputs, params.output_dtype)
        job = served.api.decode(arrays, params)
        answer = await served.batcher.submit(job)
        outcome.queue_s, outcome.compute_s = answer.queue_s, answer.compute_s
        return params, answer

    @contextmanager
    def track(self, model: str) -> Iterator[Outcome]:
        """Count the request under its status (200 or the ApiError's), with latencies when it ran."""
        label = model if model in self.metrics.windows else "_unknown"
        gauge = self.metrics.inflight.labels(label)
        gauge.inc()
        outcome = Outcome()
        try:
            yield outcome
        except ApiError as exc:
            self.metrics.request_done(label, exc.status, outcome.total_s)
            raise
        else:
            self.metrics.request_done(label, 200, outcome.total_s, outcome.queue_s, outcome.compute_s)
        finally:
            gauge.dec()
