"""Micro-batching: one batcher per model gathers compatible requests into one engine call in a worker thread.

All the limits live in `BatchLimits`; `Batcher._collect` is the one function that applies them.
"""
from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from service.errors import ApiError, overloaded
from service.model_api import Job, ModelAPI
from service.settings import Settings

log = logging.getLogger("plans.batching")


@dataclass(frozen=True)
class BatchLimits:
    """How big a batch gets, how long its first request waits for it, how many wait, how long at most."""

    max_batch_size: int
    max_queue_delay_s: float
    queue_limit: int
    timeout_s: float

    @classmethod
    def from_settings(cls, s: Settings) -> BatchLimits:
        return cls(s.max_batch_size, s.max_queue_delay_ms / 1000.0, s.queue_limit, s.request_timeout_s)


@dataclass(frozen=True)
class Answer:
    """One job's outputs and where its time went."""

    arrays: dict[str, np.ndarray]
    queue_s: float
    compute_s: float
    batch_size: int


@dataclass(eq=False)
class Pending:
    job: Job
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


BatchObserver = Callable[[int, float, list[dict[str, np.ndarray]]], None]  # (samples, compute s, answers)


class Batcher:
    """Queue -> batches of equal-key jobs -> `api.run_jobs` in one worker thread -> each job's future."""

    def __init__(self, api: ModelAPI, limits: BatchLimits, observe: BatchObserver | None = None) -> None:
        self.api, self.limits, self.observe = api, limits, observe
        self._pending: list[Pending] = []
        self._arrived = asyncio.Event()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"plans-{api.name}")
        self._task: asyncio.Task | None = None

    @property
    def queued(self) -> int:
        return len(self._pending)

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._loop(), name=f"batcher-{self.api.name}")

    async def stop(self) -> None:
        """Stop collecting, fail what still waits with 503, and let the running batch finish."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        for p in self._pending:
            if not p.future.done():
                p.future.set_exception(overloaded(f"{self.api.name}: the server is shutting down"))
        self._pending.clear()
        self._executor.shutdown(wait=True)

    async def submit(self, job: Job) -> Answer:
        """Queue a job and wait for its answer: 503 when the queue is full, 504 past the timeout."""
        if len(self._pending) >= self.limits.queue_limit:
            raise overloaded(f"{self.api.name}: {len(self._pending)} requests queued (queue_limit); retry shortly")
        p = Pending(job, asyncio.get_running_loop().create_future())
        self._pending.append(p)
        self._arrived.set()
        try:
            async with asyncio.timeout(self.limits.timeout_s):
                return await asyncio.shield(p.future)
        except TimeoutError:
            raise ApiError(504, f"{self.api.name}: no answer within request_timeout_s={self.limits.timeout_s}") from None
        finally:
            if not p.future.done():  # timed out or the client went away: drop it from the queue
                p.future.cancel()
                if p in self._pending:
                    self._pending.remove(p)

    async def _loop(self) -> None:
        while True:
            if not self._pending:
                self._arrived.clear()
                await self._arrived.wait()
                continue
            batch = await self._collect()
            if batch:
                await self._execute(batch)

    async def _collect(self) -> list[Pending]:
        """Wait until the head's key has max_batch_size samples or its max_queue_delay is over; take them."""
        if not self._pending:
            return []
        head = self._pending[0]
        deadline = head.enqueued + self.limits.max_queue_delay_s
        while self._samples(head.job.key) < self.limits.max_batch_size and (left := deadline - time.perf_counter()) > 0:
            self._arrived.clear()
            try:
                async with asyncio.timeout(left):
                    await self._arrived.wait()
            except TimeoutError:
                break
            if head.future.done():  # the head left (timeout); start over with the new head
                return []
        taken, samples = [head], head.job.batch_size  # the head always goes, so the queue can never stall on it
        for p in self._pending[1:]:
            if p.job.key == head.job.key and samples + p.job.batch_size <= self.limits.max_batch_size and not p.future.done():
                taken.append(p)
                samples += p.job.batch_size
        self._pending = [p for p in self._pending if p not in taken and not p.future.done()]
        return taken

    def _samples(self, key: tuple) -> int:
        return sum(p.job.batch_size for p in self._pending if p.job.key == key)

    def _run(self, jobs: list[Job]) -> tuple[list[dict[str, np.ndarray]], float]:
        """Worker thread: one engine call for the jobs, timed, observed for the metrics."""
        start = time.perf_counter()
        answers = self.api.run_jobs(jobs)
        compute = time.perf_counter() - start
        if self.observe is not None:
            self.observe(sum(j.batch_size for j in jobs), compute, answers)
        return answers, compute

    async def _execute(self, batch: list[Pending]) -> None:
        """Run one batch in the worker thread; a failure fails only this batch's requests."""
        start = time.perf_counter()
        jobs = [p.job for p in batch]
        try:
            answers, compute = await asyncio.get_running_loop().run_in_executor(self._executor, self._run, jobs)
        except Exception as exc:  # the engine failed on this batch: its requests get 503, the next batch runs
            log.exception("%s: batch of %d failed", self.api.name, len(jobs))
            error = exc if isinstance(exc, ApiError) else overloaded(f"{self.api.name}: inference failed for this batch ({type(exc).__name__}: {exc})")
            for p in batch:
                if not p.future.done():
                    p.future.set_exception(error)
            return
        samples = sum(j.batch_size for j in jobs)
        for p, arrays in zip(batch, answers):
            if not p.future.done():
                p.future.set_result(Answer(arrays, start - p.enqueued, compute, samples))
