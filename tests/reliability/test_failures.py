"""Failures that say what they are: an engine failure is a 500 for the one request that causes it (its batch
mates are retried alone and answered), with no engine internals in the message; shutdown answers the batch in
flight and 503s what still queues, without blocking the event loop.
"""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.batching import Batcher, BatchLimits
from service.engine import Engine
from service.errors import ApiError
from service.protocol.request import Params, Request
from service.serving import ServingAPI, serving_api
from tests.helpers.reference import direct
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import outputs_of, post

POISON = 12345.0  # an ego speed no test request sends: the injected fault fires on any batch holding it
INTERNALS = "ONNXRuntimeError injected: Non-zero status code returned while running Conv node"


def poison_engine(engine: Engine, calls: list[int]) -> None:
    """Make `engine.run` fail, with an ORT-like message, on any batch that holds a poisoned row."""
    real = engine.run

    def run(feeds, outputs=None, wide=False):
        calls.append(len(feeds["ego"]))
        if np.any(feeds["ego"][:, 0] == POISON):
            raise RuntimeError(INTERNALS)
        return real(feeds, outputs, wide)

    engine.run = run


def test_a_poisoned_request_gets_500_and_its_batch_mates_200_over_http(tiny):
    # a batch of 3 goes as soon as the third request queues: the window (the longest allowed) only waits for it, so
    # the three share one engine call unless a busy machine takes more than a second to send them
    settings = make_settings(tiny, models=["wote"], max_queue_delay_ms=1000.0, max_batch_size=3)
    requests = [make_inputs(tiny.configs["wote"], batch=1, seed=500 + i) for i in range(3)]
    requests[1]["ego"][0, 0] = POISON
    calls: list[int] = []
    with TestClient(create_app(settings)) as client:
        poison_engine(client.app.state.runtime.models["wote"].api.engines["learned"], calls)
        with ThreadPoolExecutor(3) as pool:  # three requests: one batch of three
            answers = list(pool.map(lambda x: post(client, "wote", x), requests))
    assert calls == [3, 1, 1, 1]  # the shared call failed; each member then ran alone
    bad = answers[1]
    assert bad.status_code == 500 and "retry-after" not in bad.headers
    assert "inference failed" in bad.json()["error"] and "ONNXRuntimeError" not in bad.json()["error"]
    engines = {g: Engine(tiny.model_dir / "wote" / f"{g}.onnx", warmup=False) for g in ("style", "learned")}
    for i in (0, 2):
        want = direct(engines, requests[i], "learned", 1.0)["fused_scores"]
        np.testing.assert_allclose(outputs_of(answers[i])["fused_scores"], want, atol=1e-5)


@pytest.fixture(scope="module")
def api(tiny):
    api = serving_api("wote", make_settings(tiny, max_batch_size=8))
    api.setup()
    return api


def job(api: ServingAPI, tiny, seed: int):
    return api.decode(Request(make_inputs(tiny.configs["wote"], batch=1, seed=seed), Params(outputs=("fused_scores",))))


def test_stop_answers_the_batch_in_flight_and_503s_the_queued_ones_without_blocking_the_loop(api, tiny):
    engine = api.engines["learned"]
    entered, release = threading.Event(), threading.Event()
    real = engine.run

    def slow(feeds, outputs=None, wide=False):
        entered.set()
        release.wait(10)
        return real(feeds, outputs, wide)

    limits = BatchLimits(max_batch_size=8, max_queue_delay_s=0.0, queue_limit=8, timeout_s=20.0)
    first, later = job(api, tiny, 1), [job(api, tiny, s) for s in (2, 3)]

    async def scenario():
        batcher = Batcher(api, limits)
        batcher.start()
        running = asyncio.create_task(batcher.submit(first))
        await asyncio.to_thread(entered.wait, 10)  # the lone job went to the engine at once; it is blocked there
        queued = [asyncio.create_task(batcher.submit(j)) for j in later]
        await asyncio.sleep(0.05)
        stopping = asyncio.create_task(batcher.stop())
        refused = await asyncio.gather(*queued, return_exceptions=True)  # answered while the engine is still busy
        in_flight_done_early = running.done()
        release.set()
        await stopping
        return refused, in_flight_done_early, await running

    engine.run = slow
    try:
        refused, early, answer = asyncio.run(scenario())
    finally:
        engine.run = real
    assert [r.status for r in refused] == [503, 503] and all(isinstance(r, ApiError) for r in refused)
    assert not early  # the batch in flight was not failed by stop()
    np.testing.assert_array_equal(answer.arrays["fused_scores"], real(first.feeds, ["fused_scores"])["fused_scores"])
