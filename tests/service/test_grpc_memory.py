"""A refused gRPC call frees its message at once, not when the cyclic collector next runs.

An error's traceback holds the handler's frames and their locals (the message among them) in a reference cycle;
the soak kept gigabytes of refused 8 MB calls so. Measured here with the collector off, as Python's own allocator
tracing (tracemalloc) sees it: the messages of 16 refused calls must not stay.
"""

from __future__ import annotations

import gc
import tracemalloc

import grpc
import pytest

from bench.hostile import GRPC_INFER, grpc_unserved
from tests.helpers.grpc_pair import serve_both

CALLS = 16
SIZE = 1 << 20


@pytest.fixture(scope="module")
def addr(tiny):
    with serve_both(tiny) as (_, grpc_addr):
        yield grpc_addr


def test_refused_calls_keep_none_of_their_messages(addr):
    message = grpc_unserved("nope", SIZE)
    with grpc.insecure_channel(addr, options=[("grpc.max_send_message_length", -1)]) as channel:
        infer = channel.unary_unary(GRPC_INFER)

        def refused() -> grpc.StatusCode:
            with pytest.raises(grpc.RpcError) as info:
                infer(message, timeout=30)
            return info.value.code()

        assert refused() is grpc.StatusCode.NOT_FOUND  # warm: the server's first call allocates what it keeps
        gc.collect()
        gc.disable()
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            codes = {refused() for _ in range(CALLS)}
            kept = tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()
            gc.enable()
    assert codes == {grpc.StatusCode.NOT_FOUND}
    assert kept < 4 * SIZE, f"{kept / SIZE:.1f} MiB kept after {CALLS} refused calls of {SIZE >> 20} MiB"
