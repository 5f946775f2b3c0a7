"""The sliding-window `/v1/stats` summary, merged across the worker processes of one server.

Each worker keeps its window in memory. Under `plans-serve --workers N` (a run directory is set) it also writes
the window's events to `RUN_DIR/stats/<model>.<pid>.npy` at most every FLUSH_S seconds, from a thread of its
own, and its summary merges its live window with the other workers' files, so that any worker answers for all
(percentiles from the merged events, not an average of percentiles). `time.monotonic()` is one clock for every
process of the machine, so the workers' windows line up.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

WINDOW_MAXLEN = 100_000  # events kept per model for /v1/stats
FLUSH_S = 0.5  # how stale another worker's events may be in a summary
REQUEST, BATCH = 0.0, 1.0  # the kinds of event in a shared file's (kind, t, value) rows


class Window:
    """Timestamped request latencies and batch sizes of one model over the last `span_s` seconds."""

    def __init__(self, span_s: float) -> None:
        self.span_s = span_s
        self.requests: deque[tuple[float, float]] = deque(maxlen=WINDOW_MAXLEN)  # (t, total seconds)
        self.batches: deque[tuple[float, int]] = deque(maxlen=WINDOW_MAXLEN)  # (t, samples)
        self.lock = threading.Lock()
        self.version = 0  # bumped per event: the flush thread writes only what changed

    def add(self, events: deque, value: float) -> None:
        """Record one event now and drop those past the window: memory stays rate x span, not WINDOW_MAXLEN."""
        now = time.monotonic()
        with self.lock:
            events.append((now, value))
            while now - events[0][0] > self.span_s:
                events.popleft()
            self.version += 1

    def rows(self) -> np.ndarray:
        """Every event as a (kind, t, value) row: what a worker shares."""
        with self.lock:
            requests, batches = list(self.requests), list(self.batches)
        out = np.empty((len(requests) + len(batches), 3))
        out[: len(requests), 0], out[len(requests) :, 0] = REQUEST, BATCH
        out[:, 1:] = np.array(requests + batches, dtype=np.float64).reshape(-1, 2)
        return out

    def summary(self, provider: str, others: list[np.ndarray] | None = None) -> dict[str, float | int | str]:
        """p50/p95/p99 ms, requests and inferences per second, mean batch size, over the window: this worker's
        events and `others`' rows (the other workers'), and how many workers had events in it."""
        rows = [self.rows(), *(others or [])]
        now = time.monotonic()
        recent = [r[now - r[:, 1] <= self.span_s] for r in rows]
        merged = np.concatenate(recent) if recent else np.empty((0, 3))
        lat = merged[merged[:, 0] == REQUEST, 2] * 1000.0
        sizes = merged[merged[:, 0] == BATCH, 2]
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
            "workers": sum(1 for r in recent if r.size) or 1,
            "provider": provider,
        }


class SharedWindows:
    """This worker's windows written to `directory` every FLUSH_S (when they changed); the others' read back."""

    def __init__(self, directory: Path, windows: dict[str, Window], on_flush: Callable[[], None] | None = None) -> None:
        self.dir, self.windows, self.on_flush = directory, windows, on_flush
        self.dir.mkdir(parents=True, exist_ok=True)
        self.pid = os.getpid()
        self.written = {m: -1 for m in windows}
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="plans-stats-share", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self.stopped.set()

    def _loop(self) -> None:
        while not self.stopped.wait(FLUSH_S):
            self.flush()

    def flush(self) -> None:
        """Write each changed window atomically (a reader sees the old file or the new one, never half)."""
        for model, window in self.windows.items():
            version = window.version
            if version != self.written[model]:
                tmp = self.dir / f".{model}.{self.pid}.tmp.npy"
                np.save(tmp, window.rows())
                os.replace(tmp, self.dir / f"{model}.{self.pid}.npy")
                self.written[model] = version
        if self.on_flush is not None:
            self.on_flush()

    def others(self, model: str) -> list[np.ndarray]:
        """The other workers' rows for `model` (a file vanishing or half-gone under us is skipped)."""
        rows = []
        for path in self.dir.glob(f"{model}.*.npy"):
            if path.name != f"{model}.{self.pid}.npy":
                try:
                    rows.append(np.load(path, allow_pickle=False).reshape(-1, 3))
                except (OSError, ValueError):
                    continue
        return rows
