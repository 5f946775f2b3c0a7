"""Prometheus metrics (`plans_` namespace, modelled on Triton's) and the sliding-window `/v1/stats` summary.

Under `plans-serve --workers N` (prometheus_client's multiprocess mode, `PROMETHEUS_MULTIPROC_DIR` set by the
supervisor before any worker imports prometheus_client) every worker's `/metrics` and `/v1/stats` answer for all
the workers: the counters and histograms from the multiprocess files, the gauges as live sums, the stats from the
windows each worker shares (service/stats.py).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, multiprocess

from model.contract import CHANNELS
from service.stats import SharedWindows, Window

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
COST_BUCKETS = tuple(i / 10 for i in range(1, 11))  # cost_map is a sigmoid: in [0, 1]
MULTIPROC_DIR = "PROMETHEUS_MULTIPROC_DIR"


def inference_rate(window: Window) -> float:
    """The window's inferences per second (the gauge's value)."""
    return float(window.summary("")["inferences_per_s"])


class Metrics:
    """Every metric of one app, in its own registry (tests build several apps in one process)."""

    def __init__(self, models: list[str], window_s: float, run_dir: Path | None = None) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "plans_request", "Requests answered, by model and HTTP status", ["model", "status"], registry=r
        )
        self.inferences = Counter(
            "plans_inference_count", "Samples inferred (a batch of B counts B)", ["model"], registry=r
        )
        self.executions = Counter("plans_inference_exec_count", "Engine calls (batches) run", ["model"], registry=r)
        self.queue = Histogram(
            "plans_queue_duration_seconds",
            "Time a request waited for its batch",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.compute = Histogram(
            "plans_compute_duration_seconds",
            "Engine time of the batch a request ran in",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.total = Histogram(
            "plans_request_duration_seconds",
            "Time from request to response",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch = Histogram(
            "plans_batch_size", "Samples per engine call", ["model"], buckets=BATCH_BUCKETS, registry=r
        )
        self.inflight = Gauge(
            "plans_inflight_requests", "Requests being served now", ["model"], registry=r, multiprocess_mode="livesum"
        )
        self.queued = Gauge(
            "plans_queued_requests",
            "Requests waiting in the model's queue (not yet running)",
            ["model"],
            registry=r,
            multiprocess_mode="livesum",
        )
        self.rate = Gauge(
            "plans_inferences_per_second",
            "Samples per second over the stats window",
            ["model"],
            registry=r,
            multiprocess_mode="livesum",
        )
        self.cost = Histogram(
            "plans_cost_map_mean",
            "Per-sample mean of each cost_map channel",
            ["model", "channel"],
            buckets=COST_BUCKETS,
            registry=r,
        )
        self.windows = {m: Window(window_s) for m in models}
        self.shared: SharedWindows | None = None
        if run_dir is not None:  # a worker of several: its rate is set as it shares its windows (a function gauge
            self.shared = SharedWindows(run_dir / "stats", self.windows, self._set_rates)  # is not multiprocess)
            self.shared.start()
        else:
            for m in models:
                self.rate.labels(m).set_function(functools.partial(inference_rate, self.windows[m]))
        self._cost_children = {m: [self.cost.labels(m, c) for c in CHANNELS] for m in models}

    def _set_rates(self) -> None:
        for model, window in self.windows.items():
            self.rate.labels(model).set(inference_rate(window))

    def exposition(self) -> bytes:
        """The Prometheus text of every worker (multiprocess mode), or of this app's registry."""
        if MULTIPROC_DIR not in os.environ:
            return generate_latest(self.registry)
        merged = CollectorRegistry()
        multiprocess.MultiProcessCollector(merged)
        return generate_latest(merged)

    def summary(self, model: str, provider: str) -> dict[str, float | int | str]:
        """`/v1/stats` for one model: this worker's window merged with the other workers' (when there are)."""
        others = self.shared.others(model) if self.shared is not None else None
        return self.windows[model].summary(provider, others)

    def close(self) -> None:
        if self.shared is not None:
            self.shared.stop()

    def batch_observer(self, model: str):
        """The batcher's hook for `model`: batch size, counts, per-channel mean cost (worker thread)."""
        window, batch, inferences, executions, cost = (
            self.windows[model],
            self.batch.labels(model),
            self.inferences.labels(model),
            self.executions.labels(model),
            self._cost_children[model],
        )

        def observe(samples: int, compute_s: float, answers: list[dict[str, np.ndarray]]) -> None:
            batch.observe(samples)
            inferences.inc(samples)
            executions.inc()
            window.add(window.batches, samples)
            for answer in answers:
                if "cost_map" in answer:
                    for means in answer["cost_map"].mean(axis=(2, 3)):  # (B, 4) -> one row per sample
                        # strict=False: the graph's channel count is not checked at load, and a metric
                        # must not fail the batch (it observes the channels both have)
                        for child, value in zip(cost, means, strict=False):
                            child.observe(float(value))

        return observe

    def request_done(
        self, model: str, status: int, total_s: float, queue_s: float | None = None, compute_s: float | None = None
    ) -> None:
        """Count one answered request; latencies only for successful inferences."""
        self.requests.labels(model, str(status)).inc()
        if queue_s is None:
            return
        self.queue.labels(model).observe(queue_s)
        self.compute.labels(model).observe(compute_s or 0.0)
        self.total.labels(model).observe(total_s)
        window = self.windows[model]
        window.add(window.requests, total_s)
