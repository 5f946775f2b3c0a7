"""A request alone in its worker: decoded and run on the event loop thread, on the sessions with every core's
threads (service/decode_pool.py, service/batching.py `_inline`, service/engine.py `wide`); anything else takes
the threads as before. The threads are observed, not timed."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from service.batching import Batcher, BatchLimits
from service.decode_pool import ALONE_INLINE_BYTES, DecodePool
from service.engine import Engine
from service.protocol.request import Params, Request
from service.serving import serving_api
from tests.helpers.tiny import make_inputs, make_settings


@pytest.fixture(scope="module")
def api(tiny):
    api = serving_api("wote", make_settings(tiny, max_batch_size=8, threads=1, idle_threads=2))
    api.setup()
    return api


def job(api, tiny, seed: int):
    arrays = make_inputs(tiny.configs["wote"], batch=1, seed=seed)
    return api.decode(Request(arrays, Params(outputs=("fused_scores",))))


def test_the_wide_session_has_every_core_and_answers_as_the_narrow_one(api, tiny):
    engine = api.engines["learned"]
    assert engine.wide is not None and engine.wide.get_session_options().intra_op_num_threads == 2
    assert engine.session.get_session_options().intra_op_num_threads == 1
    feeds = job(api, tiny, 3).feeds
    np.testing.assert_array_equal(engine.run(feeds, wide=True)["fused_scores"], engine.run(feeds)["fused_scores"])


def test_no_wide_session_where_it_would_not_add_threads(tiny):
    path = tiny.model_dir / "wote" / "learned.onnx"
    assert Engine(path, threads=0, wide_threads=2, warmup=False).wide is None  # ORT's default already takes all
    assert Engine(path, threads=2, wide_threads=2, warmup=False).wide is None


def engine_threads(monkeypatch) -> list[tuple[int, bool]]:
    """(thread, wide) of every engine call from now on."""
    calls: list[tuple[int, bool]] = []
    real = Engine.run

    def spy(self, feeds, outputs=None, wide=False):
        calls.append((threading.get_ident(), wide))
        return real(self, feeds, outputs, wide)

    monkeypatch.setattr(Engine, "run", spy)
    return calls


def test_a_lone_job_of_a_timed_key_runs_on_the_loop_and_wide_else_on_the_inference_thread(api, tiny, monkeypatch):
    calls = engine_threads(monkeypatch)
    limits = BatchLimits(max_batch_size=8, max_queue_delay_s=0.0, queue_limit=8, timeout_s=5.0)
    alone = [True]

    async def scenario():
        batcher = Batcher(api, limits, alone=lambda: alone[0])
        batcher.start()
        try:
            loop_thread = threading.get_ident()
            await batcher.submit(job(api, tiny, 1))  # its key not yet timed: the inference thread
            await batcher.submit(job(api, tiny, 2))  # timed, alone: inline
            alone[0] = False
            await batcher.submit(job(api, tiny, 3))  # another request in the process: the thread
            return loop_thread
        finally:
            await batcher.stop()

    loop_thread = asyncio.run(scenario())
    assert [(t == loop_thread, wide) for t, wide in calls] == [(False, False), (True, True), (False, False)]


@pytest.mark.parametrize("cheap,alone,inline", [(True, True, True), (False, True, False), (True, False, False)])
def test_a_body_over_the_threshold_decodes_inline_only_when_cheap_and_alone(cheap, alone, inline):
    pool = DecodePool(threshold_bytes=1 << 20, concurrency=1, alone=lambda: alone)

    async def decode() -> bool:
        return await pool.run(ALONE_INLINE_BYTES, threading.get_ident, cheap=cheap) == threading.get_ident()

    assert asyncio.run(decode()) is inline


def test_a_body_past_the_alone_cap_is_decoded_off_the_loop_even_alone():
    pool = DecodePool(threshold_bytes=1 << 20, concurrency=1, alone=lambda: True)

    async def decode() -> bool:
        return await pool.run(ALONE_INLINE_BYTES + 1, threading.get_ident, cheap=True) == threading.get_ident()

    assert asyncio.run(decode()) is False
