"""Shared memory in the tests: unique object names, arrays written into a segment, the V2 region route."""

from __future__ import annotations

import os
import secrets
from multiprocessing import shared_memory

import numpy as np

V2_TYPES = {"float32": "FP32", "float16": "FP16", "uint8": "UINT8", "int64": "INT64"}
REGISTER = "/v2/systemsharedmemory/region/{}/register"
# a plans-serve of several workers with shared memory on, one ORT thread each and no gRPC listener
WORKERS_SHM_ENV = {
    "PLANS_MODELS": "wote",
    "PLANS_SHARED_MEMORY": "true",
    "PLANS_THREADS": "1",
    "PLANS_DRAIN_TIMEOUT_S": "5",
    "PLANS_GRPC_PORT": "0",
}


def unique(stem: str) -> str:
    """A shared-memory object name no other test run uses (the process id and random hex)."""
    return f"plans_test_{stem}_{os.getpid()}_{secrets.token_hex(3)}"


def put(memory: shared_memory.SharedMemory, arrays: dict[str, np.ndarray], offset: int = 0) -> dict[str, dict]:
    """Arrays back to back from `offset` -> v1 shm tensor references (region named after the object)."""
    refs = {}
    for name, arr in arrays.items():
        np.frombuffer(memory.buf, arr.dtype, arr.size, offset)[:] = arr.reshape(-1)
        refs[name] = {"shm": memory.name, "offset": offset, "dtype": arr.dtype.name, "shape": list(arr.shape)}
        offset += arr.nbytes
    return refs
