"""Micro-batching: one batcher per model gathers equal-key jobs into one engine call on its own inference thread.

The loop thread does all the bookkeeping (queue, deadlines, which jobs form the next batch); the inference
thread only runs batches. One hand-off each way per batch: a `SimpleQueue.put` in, one `call_soon_threadsafe`
out. Every request's timeout sits in one heap, watched by a single `loop.call_at` for the earliest.
All the limits live in `BatchLimits`; `Batcher._take` is the one function that applies them.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from service.errors import ApiError, overloaded
from service.protocol.request import Params
from service.serving import Job, ServingAPI

log = logging.getLogger("plans.batching")
INLINE_MAX_S = 0.005  # a lone job whose key last computed within this runs on the loop thread (docs/bench.md)


@dataclass(frozen=True)
class BatchLimits:
    """How big a batch gets, how long its first request waits for it, how many wait, how long at most."""

    max_batch_size: int
    max_queue_delay_s: float
    queue_limit: int
    timeout_s: float
    priority_levels: int = 1  # Triton's meaning: level 1 is served first; a request's 0 is default_priority
    default_priority: int = 1

    @classmethod
    def from_settings(cls, s) -> BatchLimits:
        return cls(
            s.max_batch_size,
            s.max_queue_delay_ms / 1000.0,
            s.queue_limit,
            s.request_timeout_s,
            s.priority_levels,
            s.default_priority,
        )

    def level(self, priority: int) -> int:
        """A request's priority (0: the default; past the levels: the lowest) -> its queue's index, 0 served first."""
        return min(priority or self.default_priority, self.priority_levels) - 1


@dataclass(frozen=True)
class Answer:
    """One job's outputs, its parameters (they travel with the result), and where its time went."""

    arrays: dict[str, np.ndarray]
    params: Params
    queue_s: float
    compute_s: float
    engine_batch: int  # samples in the engine call this job shared (the reply's batch_size is the job's own rows)
    started: float = 0.0  # time.perf_counter() when its engine call began (queue_s ends there)

    @property
    def samples(self) -> int:
        """The job's own rows: the reply's batch_size."""
        return next(iter(self.arrays.values())).shape[0]


@dataclass(eq=False)
class Pending:
    job: Job
    future: asyncio.Future
    level: int = 0  # its priority queue's index (0 is served first)
    enqueued: float = field(default_factory=time.perf_counter)
    queued: bool = True  # still in the queue (False once taken into a batch, timed out or cancelled)


class Waiting:
    """The queued jobs, one FIFO per priority level; iterated (and so taken) highest level first."""

    def __init__(self, levels: int) -> None:
        self.levels: list[deque[Pending]] = [deque() for _ in range(levels)]

    def __len__(self) -> int:
        return sum(map(len, self.levels))

    def __iter__(self) -> Iterator[Pending]:
        return itertools.chain.from_iterable(self.levels)

    def append(self, p: Pending) -> None:
        self.levels[p.level].append(p)

    def remove(self, p: Pending) -> None:
        self.levels[p.level].remove(p)

    def head(self) -> Pending:
        """The oldest job of the highest level that has one (the queue is not empty)."""
        return next(iter(self))

    def lowest_below(self, level: int) -> Pending | None:
        """The newest job of the lowest level under `level`: the one shed to make room for a `level` job."""
        for queue_ in reversed(self.levels[level + 1 :]):
            if queue_:
                return queue_[-1]
        return None

    def none_below(self, level: int) -> bool:
        """Whether no queued job is of a lower level than `level` (a `level` request could shed none)."""
        return not any(self.levels[level + 1 :])


Outcome = dict[str, np.ndarray] | ApiError  # what the inference thread hands back per job
BatchObserver = Callable[[int, float, list[dict[str, np.ndarray]]], None]  # (samples, compute s, answers)


class Batcher:
    """Queue -> batches of equal-key jobs -> `api.run` on one inference thread -> each job's future."""

    def __init__(
        self,
        api: ServingAPI,
        limits: BatchLimits,
        observe: BatchObserver | None = None,
        gauge: Callable[[int], None] | None = None,
        alone: Callable[[], bool] | None = None,
    ) -> None:
        """`observe` sees every batch run; `gauge` gets the number of queued jobs whenever it changes; `alone` says
        whether the request being served is the only one in the process (then a cheap job runs inline)."""
        self.api, self.limits, self.observe, self.gauge, self.alone = api, limits, observe, gauge, alone
        self._cost: dict[tuple, float] = {}  # each key's last compute seconds for one job alone
        self.name = api.name
        self._queue = Waiting(limits.priority_levels)
        self._deadlines: list[tuple[float, int, Pending]] = []  # (loop time, tie-break, pending): a heap
        self._seq = itertools.count()
        self._timer: asyncio.TimerHandle | None = None
        self._collect: asyncio.TimerHandle | None = None  # the head's max_queue_delay, when one is set
        self._running: list[Pending] | None = None  # the batch on the inference thread
        self._idle: asyncio.Future | None = None  # resolved when the running batch is answered (stop waits on it)
        self._inbox: queue.SimpleQueue[list[Job] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False

    @property
    def queued(self) -> int:
        return len(self._queue)

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        """The loop `start` ran on (the futures, timers and answers are its)."""
        assert self._loop is not None, "Batcher.start() first"
        return self._loop

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._work, name=f"plans-{self.name}", daemon=True)
        self._thread.start()

    async def stop(self) -> None:
        """Refuse new jobs, answer every queued one 503, let the batch in flight finish and be answered."""
        self._stopping = True
        for timer in (self._timer, self._collect):
            if timer is not None:
                timer.cancel()
        for p in list(self._queue):
            self._queue.remove(p)
            p.queued = False
            if not p.future.done():
                p.future.set_exception(overloaded(f"{self.name}: the server is shutting down"))
        self._count()
        if self._running is not None:
            self._idle = self.loop.create_future()
            await self._idle
        self._inbox.put(None)  # the thread ends after it; nobody waits for it on the loop

    def full(self) -> bool:
        """Whether the queue is full of jobs that a request of the default level could not displace. Admission asks
        before the body is read (so before the request's own priority is known): a full queue of default jobs is
        refused early, as with one level; one holding jobs below the default level still reads the request, which
        may then take the place of one of them."""
        default = self.limits.level(0)
        return len(self._queue) >= self.limits.queue_limit and self._queue.none_below(default)

    async def submit(self, job: Job) -> Answer:
        """Queue a job and wait for its answer: 503 when the queue is full (a job of a lower level is shed for it
        first, if there is one), 504 past the timeout."""
        if self._stopping:
            raise overloaded(f"{self.name}: the server is shutting down")
        p = Pending(job, self.loop.create_future(), self.limits.level(job.priority))
        if len(self._queue) >= self.limits.queue_limit:
            self._shed(p)
        self._queue.append(p)
        self._watch(p)
        self._dispatch()
        self._count()
        try:
            return await p.future
        finally:
            if p.queued:  # cancelled (the client went away) before its batch: leave the queue
                self._queue.remove(p)
                p.queued = False
                self._count()

    def _count(self) -> None:
        if self.gauge is not None:
            self.gauge(len(self._queue))

    def _shed(self, p: Pending) -> None:
        """Make room for `p` in a full queue: the newest job of the lowest level below its own gets the 503."""
        shed = self._queue.lowest_below(p.level)
        if shed is None:
            raise overloaded(f"{self.name}: {len(self._queue)} requests queued (queue_limit); retry shortly")
        self._queue.remove(shed)
        shed.queued = False
        shed.future.set_exception(
            overloaded(f"{self.name}: the queue is full (queue_limit) and a request of higher priority took its place")
        )

    # -- the deadline heap ----------------------------------------------------------------------------
    def _watch(self, p: Pending) -> None:
        """Put the job's deadline (its own timeout, capped by request_timeout_s) in the heap; re-arm if earliest."""
        deadline = self.loop.time() + self._timeout(p.job)
        heapq.heappush(self._deadlines, (deadline, next(self._seq), p))
        if self._timer is None or deadline < self._timer.when():
            if self._timer is not None:
                self._timer.cancel()
            self._timer = self.loop.call_at(deadline, self._expire)

    def _timeout(self, job: Job) -> float:
        own = job.timeout_s
        return min(own, self.limits.timeout_s) if own is not None else self.limits.timeout_s

    def _expire(self) -> None:
        """Answer 504 to every job past its deadline, then re-arm for the earliest one left."""
        self._timer, now = None, self.loop.time()
        while self._deadlines and (self._deadlines[0][0] <= now or self._deadlines[0][2].future.done()):
            _, _, p = heapq.heappop(self._deadlines)
            if not p.future.done():
                if p.queued:
                    self._queue.remove(p)
                    p.queued = False
                limit = self._timeout(p.job)
                which = "request_timeout_s" if limit == self.limits.timeout_s else "the request's timeout"
                p.future.set_exception(ApiError(504, f"{self.name}: no answer within {which}={limit:g} s"))
        self._count()
        if self._deadlines and not self._stopping:
            self._timer = self.loop.call_at(self._deadlines[0][0], self._expire)

    # -- batches --------------------------------------------------------------------------------------
    def _dispatch(self) -> None:
        """Start the next batch if the engine is free and the head's batch is full or its delay is over."""
        if self._running is not None or not self._queue or self._stopping:
            return
        head = self._queue.head()
        wait = head.enqueued + self.limits.max_queue_delay_s - time.perf_counter()
        if wait > 0 and self._samples(head.job.key) < self.limits.max_batch_size:
            if self._collect is None:
                self._collect = self.loop.call_later(wait, self._collected)
            return
        self._running = self._take()
        jobs = [p.job for p in self._running]
        if self._inline(jobs):
            self._finished(*self._compute(jobs, wide=True))
        else:
            self._inbox.put(jobs)

    def _inline(self, jobs: list[Job]) -> bool:
        """A lone request of a key known to be cheap runs on the loop thread, on the wide sessions: no hop to the
        inference thread and back, and every core for it. Anything else (a batch, a queue behind it, another
        request in the process, a key not yet timed or slower than INLINE_MAX_S) goes to the inference thread, so
        that the loop is never held for long."""
        return (
            self.alone is not None
            and len(jobs) == 1
            and not self._queue
            and self._cost.get(jobs[0].key, math.inf) <= INLINE_MAX_S
            and self.alone()
        )

    def _collected(self) -> None:
        self._collect = None
        self._dispatch()

    def _take(self) -> list[Pending]:
        """The head (it always goes, so the queue can never stall on it) and the equal-key jobs of its priority level
        that fit beside it (with one level, every equal-key job)."""
        if self._collect is not None:
            self._collect.cancel()
            self._collect = None
        head = self._queue.head()
        self._queue.remove(head)
        taken, samples, rest = [head], head.job.samples, Waiting(len(self._queue.levels))
        for p in self._queue:  # a batch holds the head's level only: a priority-1 job never waits on a larger batch
            if p.future.done():  # cancelled a moment ago: its request is leaving
                p.queued = False
            elif (
                p.level == head.level
                and p.job.key == head.job.key
                and samples + p.job.samples <= self.limits.max_batch_size
            ):
                taken.append(p)
                samples += p.job.samples
            else:
                rest.append(p)
        self._queue = rest
        self._count()
        for p in taken:
            p.queued = False
            if p.job.hold is not None:  # the engine reads the job's feeds (maybe shared memory) until it is done
                p.job.hold.acquire()
        return taken

    def _samples(self, key: tuple) -> int:
        return sum(p.job.samples for p in self._queue if p.job.key == key)

    def _finished(self, outcomes: list[Outcome], compute: float, started: float) -> None:
        """Loop thread: answer the batch's futures (those still waiting), then start the next batch."""
        batch, self._running = self._running, None
        assert batch is not None  # a batch ran: this is its answer
        if len(batch) == 1:
            self._cost[batch[0].job.key] = compute
        samples = sum(p.job.samples for p in batch)
        for p, outcome in zip(batch, outcomes, strict=True):
            if p.job.hold is not None:
                p.job.hold.release()
            if p.future.done():  # timed out or cancelled while its batch ran
                continue
            if isinstance(outcome, ApiError):
                p.future.set_exception(outcome)
            else:
                p.future.set_result(Answer(outcome, p.job.params, started - p.enqueued, compute, samples, started))
        while self._deadlines and self._deadlines[0][2].future.done():  # keep the heap to what still waits
            heapq.heappop(self._deadlines)
        if self._idle is not None and not self._idle.done():
            self._idle.set_result(None)
        self._dispatch()

    # -- the inference thread -------------------------------------------------------------------------
    def _work(self) -> None:
        while (jobs := self._inbox.get()) is not None:
            done = self._compute(jobs)
            try:
                self.loop.call_soon_threadsafe(self._finished, *done)
            except RuntimeError:  # the loop is closed: nobody is left to answer
                return

    def _compute(self, jobs: list[Job], wide: bool = False) -> tuple[list[Outcome], float, float]:
        """Run the jobs and tell `observe`: (outcomes, compute seconds, start time)."""
        started = time.perf_counter()
        outcomes = self._run(jobs, wide)
        compute = time.perf_counter() - started
        answered = [(j, o) for j, o in zip(jobs, outcomes, strict=True) if not isinstance(o, ApiError)]
        if self.observe is not None and answered:
            self.observe(sum(j.samples for j, _ in answered), compute, [o for _, o in answered])
        return outcomes, compute, started

    def _run(self, jobs: list[Job], wide: bool = False) -> list[Outcome]:
        """One engine call for the jobs; if it fails, each job alone, so that only a failing job gets the error."""
        try:
            answers: list[Outcome] = list(self.api.run(jobs, wide))
        except Exception as exc:
            if len(jobs) == 1:
                return [self._failure(exc, jobs[0])]
            log.warning("%s: batch of %d failed (%s); running its jobs one by one", self.name, len(jobs), _line(exc))
            return [outcome for job in jobs for outcome in self._run([job])]
        return answers

    def _failure(self, exc: Exception, job: Job) -> ApiError:
        """An ApiError as it is; anything else a 500 without the engine's internals (they go to the log, one line)."""
        if isinstance(exc, ApiError):
            return exc
        log.error("%s: inference failed on %s (%d samples): %s", self.name, job.graph, job.samples, _line(exc))
        return ApiError(500, f"{self.name}: inference failed for this request; the server log has the cause")


def _line(exc: Exception) -> str:
    """An exception as one log line (ONNX Runtime's messages span several)."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"
