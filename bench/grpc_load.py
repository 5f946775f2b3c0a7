"""The service over gRPC for the benchmarks: a `latency` caller (tritonclient.grpc, as a Triton user runs it) and
a bounded closed-loop load generator for `load` (wrk speaks HTTP/1.1 only and ghz is not installable here).

The generator is grpc.aio in this process: N workers, each on its own channel (its own HTTP/2 connection, as wrk's
N connections), each sending one pre-serialized ModelInferRequest and waiting for its answer, until the run's time
is up. It drives closed loops only (no fixed arrival rate, so no open-loop rows), and it is Python: at a few
thousand calls/s its own CPU competes with the server's on a small machine, which its `client_cpu_s` reports.
"""

from __future__ import annotations

import asyncio
import time

import grpc
import numpy as np
import psutil
import tritonclient.grpc as tg
import tritonclient.grpc.service_pb2 as triton_pb2
from tritonclient.utils import np_to_triton_dtype

from bench import server, wire

METHOD = "/inference.GRPCInferenceService/ModelInfer"
UNLIMITED = [("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1)]
TIMEOUT_S = 10.0  # per call, as wrk's --timeout


def address(srv: server.Server) -> str:
    """The gRPC host:port of a service started by `bench.server.service`."""
    return f"{server.HOST}:{srv.env['PLANS_GRPC_PORT']}"


def request_message(model: str, feeds: dict[str, np.ndarray], outputs: list[str]) -> bytes:
    """A serialized ModelInferRequest with raw input contents, built with Triton's own message classes."""
    inputs, params = wire.split_feeds(feeds)
    request = triton_pb2.ModelInferRequest(model_name=model)
    for name, arr in inputs.items():
        request.inputs.add(name=name, datatype=np_to_triton_dtype(arr.dtype), shape=list(arr.shape))
        request.raw_input_contents.append(np.ascontiguousarray(arr).tobytes())
    for key, value in params.items():
        request.parameters[key].double_param = value
    for name in outputs:
        request.outputs.add(name=name)
    return request.SerializeToString()


class GrpcCaller:
    """tritonclient.grpc, raw tensor contents both ways: the gRPC twin of bench.wire.V2Caller."""

    def __init__(self, target: str, model: str, outputs: list[str], timeout_s: float = TIMEOUT_S) -> None:
        self.client = tg.InferenceServerClient(target, channel_args=UNLIMITED)
        self.model, self.outputs, self.timeout_s = model, outputs, timeout_s
        self.last_timing: dict[str, float] = {}

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        inputs, params = wire.split_feeds(feeds)
        tensors = []
        for name, arr in inputs.items():
            tensor = tg.InferInput(name, list(arr.shape), np_to_triton_dtype(arr.dtype))
            tensor.set_data_from_numpy(arr)
            tensors.append(tensor)
        result = self.client.infer(
            self.model,
            tensors,
            outputs=[tg.InferRequestedOutput(n) for n in self.outputs],
            parameters=params,
            client_timeout=self.timeout_s,
        )
        timing = result.get_response().parameters
        self.last_timing = {k.removesuffix("_ms"): v.double_param for k, v in timing.items()}
        return {n: result.as_numpy(n) for n in self.outputs}

    def close(self) -> None:
        self.client.close()


async def _closed_loop(target: str, message: bytes, connections: int, duration_s: float) -> tuple[list[float], int]:
    """(latencies in s, errors) of `connections` workers calling back to back for `duration_s`."""
    channels = [grpc.aio.insecure_channel(target, options=UNLIMITED) for _ in range(connections)]
    latencies: list[float] = []
    errors = 0
    stop = time.perf_counter() + duration_s

    async def worker(channel: grpc.aio.Channel) -> None:
        nonlocal errors
        call = channel.unary_unary(METHOD)  # bytes in, bytes out: no protobuf work in the client's loop
        while time.perf_counter() < stop:
            start = time.perf_counter()
            try:
                await call(message, timeout=TIMEOUT_S)
            except grpc.aio.AioRpcError:
                errors += 1
                continue
            latencies.append(time.perf_counter() - start)

    try:
        await asyncio.gather(*(worker(c) for c in channels))
    finally:
        await asyncio.gather(*(c.close() for c in channels))
    return latencies, errors


def closed_loop(target: str, message: bytes, samples: int, connections: int, duration_s: float) -> dict:
    """One closed-loop run against `target`, in the shape of `bench.loadgen.run_wrk`'s result."""
    me = psutil.Process()
    cpu0 = sum(me.cpu_times()[:2])  # user + system
    start = time.perf_counter()
    latencies, errors = asyncio.run(_closed_loop(target, message, connections, duration_s))
    elapsed = time.perf_counter() - start
    ms = np.asarray(latencies) * 1e3
    pct = {f"p{q}": float(np.percentile(ms, q)) if ms.size else float("nan") for q in (50, 95, 99)}
    done = len(latencies)
    return {
        "rps": done / elapsed,
        "samples_per_s": done * samples / elapsed,
        "latency_ms": pct,
        "errors": errors,
        "late": 0,
        "requests": done + errors,
        "client_cpu_s": sum(me.cpu_times()[:2]) - cpu0,
    }


def measure(srv: server.Server, message: bytes, samples: int, connections: int, duration_s: float) -> dict:
    """`closed_loop` against a service of `bench.server`, with the server's CPU seconds over it."""
    cpu0 = srv.cpu_seconds()
    result = closed_loop(address(srv), message, samples, connections, duration_s)
    return result | {"server_cpu_s": srv.cpu_seconds() - cpu0}
