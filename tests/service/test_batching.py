"""Micro-batching: concurrent requests share engine calls yet each gets its own answer; limits answer 503/504;
a failing engine call answers 500 to its own request only."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from service.batching import Batcher, BatchLimits
from service.client import AsyncClient
from service.engine import Engine
from service.errors import ApiError
from service.protocol.request import Params, Request
from service.serving import ServingAPI, serving_api
from tests.helpers.engine import held_engine
from tests.helpers.reference import direct
from tests.helpers.tiny import make_inputs, make_settings


def counter(url: str, name: str) -> float:
    families = text_string_to_metric_families(httpx.get(f"{url}/metrics").text)
    return sum(s.value for f in families for s in f.samples if s.name == name and s.labels.get("model") == "wote")


def test_concurrent_distinct_requests_each_get_their_own_answer(server, tiny):
    cases = [dict(batch=1 + i % 3, anchors=(8, 16)[i % 2], seed=100 + i, history=i % 5 == 0) for i in range(40)]
    requests = [
        (make_inputs(tiny.configs["wote"], **c), "rule" if i % 3 == 0 else "learned", 0.25 * (i % 4))
        for i, c in enumerate(cases)
    ]
    execs_before = counter(server, "plans_inference_exec_count_total")

    async def send_all():
        async with AsyncClient(server) as client:
            return await asyncio.gather(
                *[client.predict("wote", **x, cost_source=s, lam=lam) for x, s, lam in requests]
            )

    answers = asyncio.run(send_all())
    engines = {g: Engine(tiny.model_dir / "wote" / f"{g}.onnx", warmup=False) for g in ("style", "learned", "rule")}
    for (inputs, source, lam), got in zip(requests, answers, strict=True):
        want = direct(engines, inputs, source, lam)
        for name in ("fused_scores", "anchor_cost", "best_anchor"):
            np.testing.assert_allclose(got[name], want[name], atol=1e-5, err_msg=name)
    executions = counter(server, "plans_inference_exec_count_total") - execs_before
    assert executions < len(requests)  # some requests shared an engine call


@pytest.fixture(scope="module")
def api(tiny):
    api = serving_api("wote", make_settings(tiny, max_batch_size=8))
    api.setup()
    return api


def job(api: ServingAPI, tiny, seed: int, anchors: int = 16):
    arrays = make_inputs(tiny.configs["wote"], batch=1, anchors=anchors, seed=seed)
    return api.decode(Request(arrays, Params(outputs=("fused_scores",))))


def run(coro_fn, api: ServingAPI, limits: BatchLimits):
    """Run `coro_fn(batcher)` with a started batcher, stopping it after."""

    async def main():
        batcher = Batcher(api, limits)
        batcher.start()
        try:
            return await coro_fn(batcher)
        finally:
            await batcher.stop()

    return asyncio.run(main())


def test_full_queue_answers_503_with_retry_after(api, tiny):
    limits = BatchLimits(max_batch_size=8, max_queue_delay_s=0.3, queue_limit=2, timeout_s=5.0)

    async def scenario(batcher):
        waiting = [asyncio.create_task(batcher.submit(job(api, tiny, s))) for s in (1, 2)]
        await asyncio.sleep(0.05)  # both queued, the batch window still open
        with pytest.raises(ApiError) as refused:
            await batcher.submit(job(api, tiny, 3))
        answers = await asyncio.gather(*waiting)
        return refused.value, answers

    refused, answers = run(scenario, api, limits)
    assert refused.status == 503 and refused.headers["Retry-After"] == "1"
    assert [a.engine_batch for a in answers] == [2, 2]  # the two queued ones ran as one batch


def test_request_past_its_timeout_gets_504_and_leaves_the_queue(api, tiny):
    limits = BatchLimits(max_batch_size=8, max_queue_delay_s=0.5, queue_limit=8, timeout_s=0.05)

    async def scenario(batcher):
        with pytest.raises(ApiError) as late:
            await batcher.submit(job(api, tiny, 4))
        return late.value, batcher.queued

    late, queued = run(scenario, api, limits)
    assert late.status == 504 and queued == 0


def test_failing_batch_fails_only_its_requests(api, tiny):
    limits = BatchLimits(max_batch_size=8, max_queue_delay_s=0.05, queue_limit=8, timeout_s=5.0)
    good = job(api, tiny, 5, anchors=16)
    bad = job(api, tiny, 6, anchors=8)  # another key: its own batch
    bad.feeds["ego"] = bad.feeds["ego"].astype(np.float64)  # past validation: ONNX Runtime refuses the dtype

    async def scenario(batcher):
        results = await asyncio.gather(batcher.submit(bad), batcher.submit(good), return_exceptions=True)
        after = await batcher.submit(job(api, tiny, 7, anchors=8))  # the next batch of the failed key runs
        return results, after

    (failed, ok), after = run(scenario, api, limits)
    assert isinstance(failed, ApiError) and failed.status == 500 and "Retry-After" not in failed.headers
    want = api.engines["learned"].run(good.feeds, ["fused_scores"])["fused_scores"]
    np.testing.assert_array_equal(ok.arrays["fused_scores"], want)
    assert after.arrays["fused_scores"].shape == (1, 8)


PRIORITY = dict(max_batch_size=1, max_queue_delay_s=0.0, timeout_s=5.0, priority_levels=2, default_priority=2)


def prioritized(api: ServingAPI, tiny, seed: int, priority: int):
    j = job(api, tiny, seed)
    j.priority = priority
    return j


def test_a_priority_1_job_runs_before_default_ones_queued_earlier(api, tiny, monkeypatch):
    """One job per batch: while the first is held on the engine, two default jobs and then a priority-1 job queue;
    the priority-1 job is taken next, then the others in their order."""
    limits = BatchLimits(queue_limit=8, **PRIORITY)
    done: list[str] = []

    async def scenario(batcher):
        async def one(name: str, priority: int, seed: int):
            await batcher.submit(prioritized(api, tiny, seed, priority))
            done.append(name)

        with held_engine(monkeypatch) as (entered, release):
            running = asyncio.create_task(one("first", 0, 1))
            assert await asyncio.to_thread(entered.wait, 30)
            rest = [asyncio.create_task(one(n, p, s)) for n, p, s in (("b", 0, 2), ("c", 2, 3), ("urgent", 1, 4))]
            await asyncio.sleep(0.05)  # all three queued behind the held one
            release.set()
            await asyncio.gather(running, *rest)

    run(scenario, api, limits)
    assert done == ["first", "urgent", "b", "c"]  # 0 is the default level (2): b and c keep their order


def test_a_full_queue_sheds_its_newest_lowest_job_for_a_higher_one_and_refuses_an_equal_one(api, tiny, monkeypatch):
    limits = BatchLimits(queue_limit=2, **PRIORITY)

    async def scenario(batcher):
        with held_engine(monkeypatch) as (entered, release):
            running = asyncio.create_task(batcher.submit(prioritized(api, tiny, 1, 0)))
            assert await asyncio.to_thread(entered.wait, 30)
            old = asyncio.create_task(batcher.submit(prioritized(api, tiny, 2, 2)))
            await asyncio.sleep(0.02)
            new = asyncio.create_task(batcher.submit(prioritized(api, tiny, 3, 2)))
            await asyncio.sleep(0.02)  # the queue is full: old, new
            urgent = asyncio.create_task(batcher.submit(prioritized(api, tiny, 4, 1)))
            await asyncio.sleep(0.02)
            with pytest.raises(ApiError) as equal:  # queue: urgent, old; nothing below level 2 to shed
                await batcher.submit(prioritized(api, tiny, 5, 2))
            full = batcher.full()  # full for admission: a default-level request could shed nothing
            release.set()
            results = await asyncio.gather(running, old, new, urgent, return_exceptions=True)
        return equal.value, full, results

    equal, full, (first, old, new, urgent) = run(scenario, api, limits)
    assert isinstance(new, ApiError) and new.status == 503 and "higher priority" in new.message
    assert not isinstance(old, Exception) and not isinstance(urgent, Exception) and not isinstance(first, Exception)
    assert equal.status == 503 and "queue_limit" in equal.message and full


def test_the_queued_gauge_follows_the_queue_and_ends_at_zero(api, tiny, monkeypatch):
    seen: list[int] = []
    limits = BatchLimits(queue_limit=8, **PRIORITY)

    async def scenario():
        batcher = Batcher(api, limits, gauge=seen.append)
        batcher.start()
        try:
            with held_engine(monkeypatch) as (entered, release):
                first = asyncio.create_task(batcher.submit(job(api, tiny, 1)))
                assert await asyncio.to_thread(entered.wait, 30)
                rest = [asyncio.create_task(batcher.submit(job(api, tiny, s))) for s in (2, 3, 4)]
                await asyncio.sleep(0.05)
                release.set()
                await asyncio.gather(first, *rest)
        finally:
            await batcher.stop()

    asyncio.run(scenario())
    assert max(seen) == 3 and seen[-1] == 0  # three waited behind the first; none is left


def test_a_priority_past_the_levels_is_the_lowest_level():
    limits = BatchLimits(queue_limit=8, **PRIORITY)
    assert [limits.level(p) for p in (0, 1, 2, 3, 99)] == [1, 0, 1, 1, 1]


def test_a_batch_holds_one_level_so_a_priority_1_job_runs_alone_before_the_default_ones(api, tiny, monkeypatch):
    """Batches of up to 8: behind a held job, three default jobs and one priority-1 job queue; the priority-1 job runs
    in a batch of its own (not filled with the default ones), then the three together."""
    limits = BatchLimits(
        max_batch_size=8, max_queue_delay_s=0.0, queue_limit=8, timeout_s=5.0, priority_levels=2, default_priority=2
    )

    async def scenario(batcher):
        with held_engine(monkeypatch) as (entered, release):
            first = asyncio.create_task(batcher.submit(prioritized(api, tiny, 1, 0)))
            assert await asyncio.to_thread(entered.wait, 30)
            rest = [asyncio.create_task(batcher.submit(prioritized(api, tiny, s, 0))) for s in (2, 3, 4)]
            urgent = asyncio.create_task(batcher.submit(prioritized(api, tiny, 5, 1)))
            await asyncio.sleep(0.05)
            release.set()
            answers = await asyncio.gather(first, urgent, *rest)
        return [a.engine_batch for a in answers]

    assert run(scenario, api, limits) == [1, 1, 3, 3, 3]


def test_admission_reads_a_request_only_when_a_default_one_could_shed_a_queued_job(api, tiny, monkeypatch):
    """A full queue of default-level jobs is refused before the body (as with one level); with default 1 and the
    queue full of level-2 jobs, a request is still read: it may take the place of one of them."""
    results = {}
    for default in (2, 1):
        limits = BatchLimits(
            max_batch_size=1,
            max_queue_delay_s=0.0,
            queue_limit=2,
            timeout_s=5.0,
            priority_levels=2,
            default_priority=default,
        )

        async def scenario(batcher):
            with held_engine(monkeypatch) as (entered, release):
                first = asyncio.create_task(batcher.submit(prioritized(api, tiny, 1, 0)))
                assert await asyncio.to_thread(entered.wait, 30)
                queued = [asyncio.create_task(batcher.submit(prioritized(api, tiny, s, 2))) for s in (2, 3)]
                await asyncio.sleep(0.05)
                full = batcher.full()
                release.set()
                await asyncio.gather(first, *queued)
            return full

        results[default] = run(scenario, api, limits)
    assert results == {2: True, 1: False}
