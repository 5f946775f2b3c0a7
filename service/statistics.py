"""Triton's statistics extension (`GET /v2/models[/{model}]/stats`, gRPC ModelStatistics), read from the metrics.

Every figure comes from the Prometheus registry that `/metrics` exposes: under `plans-serve --workers N` the
multiprocess files of every worker, so any worker answers for all of them, and the statistics agree with
`/metrics` by construction (success is `plans_request_total{status="200"}`, queue and compute infer are the
`plans_queue_duration_seconds` and `plans_compute_duration_seconds` histograms). What Triton reports and the
metrics did not hold yet is recorded here, as series of their own (so `/metrics` shows them too):

- compute input: `ServingAPI.decode`, checking and casting a request's arrays into its graph's feeds, and compute
  output: `ServingAPI.encode`, the outputs asked for in the output dtype, both per successful request. They run
  before the queue and after the batch, not inside the engine call, so `batch_stats` has compute infer only
  (its compute input and output are zero);
- the time failed requests took (every answer but a 200, 499 included), engine calls and their seconds per batch
  size, and the time of the last successful inference.
"""

from __future__ import annotations

import os
import time
from collections import defaultdict
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, multiprocess

from model.contract import MODEL_VERSION
from service.batching import BatchObserver
from service.metrics import MULTIPROC_DIR, Metrics

NS = 1e9
Labels = tuple[tuple[str, str], ...]  # a sample's labels, sorted


class Statistics:
    """The series Triton's statistics need beside the metrics, and the statistics read back from all of them."""

    def __init__(self, metrics: Metrics) -> None:
        self.metrics, r = metrics, metrics.registry
        self.compute_input = Counter(
            "plans_compute_input_seconds", "Time checking and casting requests' inputs", ["model"], registry=r
        )
        self.compute_output = Counter(
            "plans_compute_output_seconds", "Time selecting and casting requests' outputs", ["model"], registry=r
        )
        self.failed_seconds = Counter(
            "plans_request_failure_seconds", "Time from request to an error answer", ["model"], registry=r
        )
        self.executions = Counter(
            "plans_batch_execution", "Engine calls by batch size", ["model", "batch_size"], registry=r
        )
        self.execution_seconds = Counter(
            "plans_batch_compute_seconds", "Engine time by batch size", ["model", "batch_size"], registry=r
        )
        self.last = Gauge(
            "plans_last_inference_timestamp_seconds",
            "Unix time of the last successful inference",
            ["model"],
            registry=r,
            multiprocess_mode="max",  # the latest of every worker's
        )

    # -- recording (Runtime.track and the batcher's observer) ----------------------------------------
    def succeeded(self, model: str, input_s: float, output_s: float) -> None:
        self.compute_input.labels(model).inc(input_s)
        self.compute_output.labels(model).inc(output_s)
        self.last.labels(model).set(time.time())

    def failed(self, model: str, total_s: float) -> None:
        self.failed_seconds.labels(model).inc(total_s)

    def observer(self, model: str, observe: BatchObserver) -> BatchObserver:
        """`observe` (the metrics' batch observer) that also counts the call under its batch size."""

        def counted(samples: int, compute_s: float, answers: list) -> None:
            observe(samples, compute_s, answers)
            self.executions.labels(model, str(samples)).inc()
            self.execution_seconds.labels(model, str(samples)).inc(compute_s)

        return counted

    # -- reading -------------------------------------------------------------------------------------
    def samples(self) -> dict[str, dict[Labels, float]]:
        """Every sample now, by name and labels: every worker's (multiprocess mode) or this app's, as
        Metrics.exposition chooses."""
        registry = self.metrics.registry
        if MULTIPROC_DIR in os.environ:
            registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(registry)
        out: dict[str, dict[Labels, float]] = defaultdict(dict)
        for family in registry.collect():
            for s in family.samples:
                out[s.name][tuple(sorted(s.labels.items()))] = s.value
        return out

    def models(self, names: list[str]) -> dict[str, Any]:
        """Triton's statistics response for `names`, from one read of the samples."""
        samples = self.samples()
        return {"model_stats": [model_stats(name, samples) for name in names]}


def model_stats(model: str, samples: dict[str, dict[Labels, float]]) -> dict[str, Any]:
    """One model's statistics in Triton's JSON form (durations in ns)."""

    def value(name: str, **labels: str) -> float:
        return samples.get(name, {}).get(tuple(sorted({"model": model, **labels}.items())), 0.0)

    def duration(count: float, seconds: float) -> dict[str, int]:
        return {"count": int(count), "ns": round(seconds * NS)}

    def per_success(seconds: float) -> dict[str, int]:
        # one count for every duration of a successful request: the series are read one after another while other
        # workers answer, and perf_analyzer refuses compute counts that differ
        return duration(success, seconds)

    answered = {
        dict(k).get("status"): v
        for k, v in samples.get("plans_request_total", {}).items()
        if dict(k).get("model") == model
    }
    success = answered.pop("200", 0.0)
    zero = duration(0, 0.0)
    return {
        "name": model,
        "version": MODEL_VERSION,
        "last_inference": round(value("plans_last_inference_timestamp_seconds") * 1000),
        "inference_count": int(value("plans_inference_count_total")),
        "execution_count": int(value("plans_inference_exec_count_total")),
        "inference_stats": {
            "success": per_success(value("plans_request_duration_seconds_sum")),
            "fail": duration(sum(answered.values()), value("plans_request_failure_seconds_total")),
            "queue": per_success(value("plans_queue_duration_seconds_sum")),
            "compute_input": per_success(value("plans_compute_input_seconds_total")),
            "compute_infer": per_success(value("plans_compute_duration_seconds_sum")),
            "compute_output": per_success(value("plans_compute_output_seconds_total")),
            "cache_hit": zero,
            "cache_miss": zero,
        },
        "batch_stats": batch_stats(model, samples),
        "memory_usage": [],
    }


def batch_stats(model: str, samples: dict[str, dict[Labels, float]]) -> list[dict[str, Any]]:
    """Engine calls per batch size, smallest first: compute infer only (input and output are per request)."""
    seconds = samples.get("plans_batch_compute_seconds_total", {})
    out = []
    for labels, count in samples.get("plans_batch_execution_total", {}).items():
        fields = dict(labels)
        if fields["model"] == model and count:
            zero = {"count": int(count), "ns": 0}
            infer = {"count": int(count), "ns": round(seconds.get(labels, 0.0) * NS)}
            out.append(
                (int(fields["batch_size"]), {"compute_input": zero, "compute_infer": infer, "compute_output": zero})
            )
    return [{"batch_size": size, **fields} for size, fields in sorted(out, key=lambda item: item[0])]
