"""Prometheus metrics (`plans_` namespace, modelled on Triton's) and the sliding-window `/v1/stats` summary."""
from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

CHANNELS = ("dynamic", "offroad", "static", "drivability")  # the contract's channel order
LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
COST_BUCKETS = tuple(i / 10 for i in range(1, 11))  # cost_map is a sigmoid: in [0, 1]
WINDOW_MAXLEN = 100_000  # events kept per model for /v1/stats


class Window:
    """Timestamped request latencies and batch sizes of one model over the last `span_s` seconds."""

    def __init__(self, span_s: float) -> None:
        self.span_s = span_s
        self.requests: deque[tuple[float, float]] = deque(maxlen=WINDOW_MAXLEN)  # (t, total seconds)
        self.batches: deque[tuple[float, int]] = deque(maxlen=WINDOW_MAXLEN)  # (t, samples)
        self.lock = threading.Lock()

    def add(self, events: deque, value: float) -> None:
        """Record one event now and drop those past the window: memory stays rate x span, not WINDOW_MAXLEN."""
        now = time.monotonic()
        with self.lock:
            events.append((now, value))
            while now - events[0][0] > self.span_s:
                events.popleft()

    def summary(self, provider: str) -> dict[str, float | int | str]:
        """p50/p95/p99 ms, requests and inferences per second, mean batch size, over the window."""
        now = time.monotonic()
        with self.lock:
            lat = np.array([s for t, s in self.requests if now - t <= self.span_s]) * 1000.0
            sizes = np.array([n for t, n in self.batches if now - t <= self.span_s])
        p50, p95, p99 = np.percentile(lat, (50, 95, 99)) if lat.size else (0.0, 0.0, 0.0)
        return {
            "requests": int(lat.size),
            "p50_ms": round(float(p50), 3),
            "p95_ms": round(float(p95), 3),
            "p99_ms": round(float(p99), 3),
            "requests_per_s": round(lat.size / self.span_s, 3),
            "inferences_per_s": round(float(sizes.sum()) / self.span_s, 3),
            "mean_batch_size": round(float(sizes.mean()), 3) if sizes.size else 0.0,
            "window_s": self.span_s,
            "provider": provider,
        }


class Metrics:
    """Every metric of one app, in its own registry (tests build several apps in one process)."""

    def __init__(self, models: list[str], window_s: float) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("plans_request", "Requests answered, by model and HTTP status", ["model", "status"], registry=r)
        self.inferences = Counter("plans_inference_count", "Samples inferred (a batch of B counts B)", ["model"], registry=r)
        self.executions = Counter("plans_inference_exec_count", "Engine calls (batches) run", ["model"], registry=r)
        self.queue = Histogram("plans_queue_duration_seconds", "Time a request waited for its batch", ["model"], buckets=LATENCY_BUCKETS, registry=r)
        self.compute = Histogram("plans_compute_duration_seconds", "Engine time of the batch a request ran in", ["model"], buckets=LATENCY_BUCKETS, registry=r)
        self.total = Histogram("plans_request_duration_seconds", "Time from request to response", ["model"], buckets=LATENCY_BUCKETS, registry=r)
        self.batch = Histogram("plans_batch_size", "Samples per engine call", ["model"], buckets=BATCH_BUCKETS, registry=r)
        self.inflight = Gauge("plans_inflight_requests", "Requests being served now", ["model"], registry=r)
        self.rate = Gauge("plans_inferences_per_second", "Samples per second over the stats window", ["model"], registry=r)
        self.cost = Histogram("plans_cost_map_mean", "Per-sample mean of each cost_map channel", ["model", "channel"], buckets=COST_BUCKETS, registry=r)
        self.windows = {m: Window(window_s) for m in models}
        for m in models:
            self.rate.labels(m).set_function(lambda w=self.windows[m]: w.summary("")["inferences_per_s"])
        self._cost_children = {m: [self.cost.labels(m, c) for c in CHANNELS] for m in models}

    def batch_observer(self, model: str):
        """The batcher's hook for `model`: batch size, counts, per-channel mean cost (worker thread)."""
        window, batch, inferences, executions, cost = self.windows[model], self.batch.labels(model), self.inferences.labels(model), self.executions.labels(model), self._cost_children[model]

        def observe(samples: int, compute_s: float, answers: list[dict[str, np.ndarray]]) -> None:
            batch.observe(samples)
            inferences.inc(samples)
            executions.inc()
            window.add(window.batches, samples)
            for answer in answers:
                if "cost_map" in answer:
                    for means in answer["cost_map"].mean(axis=(2, 3)):  # (B, 4) -> one row per sample
                        for child, value in zip(cost, means):
                            child.observe(float(value))

        return observe

    def request_done(self, model: str, status: int, total_s: float, queue_s: float | None = None, compute_s: float | None = None) -> None:
        """Count one answered request; latencies only for successful inferences."""
        self.requests.labels(model, str(status)).inc()
        if queue_s is None:
            return
        self.queue.labels(model).observe(queue_s)
        self.compute.labels(model).observe(compute_s or 0.0)
        self.total.labels(model).observe(total_s)
        window = self.windows[model]
        window.add(window.requests, total_s)
