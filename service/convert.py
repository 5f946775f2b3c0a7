"""The per-request array work of the hot path, each done once and without temporaries where numpy has them:
float16 <-> float32 by an ONNX Runtime Cast (vectorised; numpy's astype converts element by element) and
the NaN/Inf check by two integer reductions over the float bits (np.isfinite allocates a bool per element)."""

from __future__ import annotations

import threading

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper

ONNX_TYPES = {np.dtype(np.float16): TensorProto.FLOAT16, np.dtype(np.float32): TensorProto.FLOAT}
_sessions: dict[tuple[np.dtype, np.dtype], ort.InferenceSession] = {}
_lock = threading.Lock()
CHUNK = 1 << 18  # elements per pass of the finiteness check: 1 MiB of float32, within a core's L2


def _cast_session(src: np.dtype, dst: np.dtype) -> ort.InferenceSession:
    """A one-node Cast graph src -> dst on one CPU thread, built on first use."""
    with _lock:
        if (src, dst) not in _sessions:
            graph = helper.make_graph(
                [helper.make_node("Cast", ["x"], ["y"], to=ONNX_TYPES[dst])],
                "cast",
                [helper.make_tensor_value_info("x", ONNX_TYPES[src], None)],
                [helper.make_tensor_value_info("y", ONNX_TYPES[dst], None)],
            )
            model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            _sessions[src, dst] = ort.InferenceSession(
                model.SerializeToString(), opts, providers=["CPUExecutionProvider"]
            )
        return _sessions[src, dst]


def cast(arr: np.ndarray, dtype: np.dtype | str) -> np.ndarray:
    """`arr.astype(dtype)` with round-to-nearest-even, for float16 <-> float32; other casts go to numpy."""
    src, dst = arr.dtype.newbyteorder("="), np.dtype(dtype)
    if src == dst:
        return arr
    if src not in ONNX_TYPES or dst not in ONNX_TYPES or arr.size == 0:
        return arr.astype(dst)
    return _cast_session(src, dst).run(None, {"x": np.ascontiguousarray(arr, dtype=src)})[0]


def all_finite(arr: np.ndarray, chunk: int = CHUNK) -> bool:
    """No NaN or Inf in a float array.

    +Inf/+NaN are the signed bit patterns >= +Inf's, -Inf/-NaN the unsigned >= -Inf's.
    Both reductions run chunk by chunk, so that the second reads the chunk from cache, not memory. A tensor at an
    odd offset of its body (gRPC's and V2's raw bytes, msgpack's bin) is copied chunk by chunk into an aligned
    scratch first: numpy's reductions over unaligned data skip their vector loops (about 4x slower here)."""
    signed, unsigned = np.dtype(f"<i{arr.dtype.itemsize}"), np.dtype(f"<u{arr.dtype.itemsize}")
    flat = np.ascontiguousarray(arr).reshape(-1)
    pos_inf, neg_inf = np.array(np.inf, flat.dtype).view(signed), np.array(-np.inf, flat.dtype).view(unsigned)
    scratch = None if flat.flags.aligned else np.empty(min(chunk, flat.size), flat.dtype)
    for start in range(0, flat.size, chunk):
        part = flat[start : start + chunk]
        if scratch is not None:
            scratch[: part.size] = part
            part = scratch[: part.size]
        if part.view(signed).max() >= pos_inf or part.view(unsigned).max() >= neg_inf:
            return False
    return True
