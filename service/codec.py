"""The v1 wire codec: msgpack or JSON bodies, tensors `{"dtype", "shape", "data"}` (little-endian, C order).

A tensor's bytes come from one place, `tensor_buffer`: inline msgpack bin, base64 text, or a range of a
registered shared-memory region (`{"dtype", "shape", "shm": REGION, "offset": N}`, read as a view on the
mapping). Sizes are checked from the declared header before any array is built. This module has no
FastAPI in it; the client reuses it.
"""
from __future__ import annotations

import base64
import binascii
import json
import math
from typing import Any

import msgpack
import numpy as np

from service.errors import ApiError, bad_request, unprocessable
from service.shm import Lease, count

MSGPACK = "application/msgpack"
JSON = "application/json"
MEDIA_TYPES = {MSGPACK: MSGPACK, "application/x-msgpack": MSGPACK, JSON: JSON}
WIRE_DTYPES = {name: np.dtype(name).newbyteorder("<") for name in ("float32", "float16", "uint8", "int64")}
MAX_RANK = 8
LIST_DTYPE = np.dtype("float64")  # nested lists decode to float64; the model API casts them to the graph's dtype


def body_format(content_type: str | None) -> str:
    """The request's media type (msgpack or JSON), or 415."""
    media = (content_type or "").split(";")[0].strip().lower()
    if media not in MEDIA_TYPES:
        raise ApiError(415, f"Content-Type: expected {MSGPACK} or {JSON}, got {content_type!r}")
    return MEDIA_TYPES[media]


def response_format(accept: str | None, request_format: str) -> str:
    """The first media type of Accept that we speak, else the request's."""
    for part in (accept or "").split(","):
        media = part.split(";")[0].strip().lower()
        if media in MEDIA_TYPES:
            return MEDIA_TYPES[media]
    return request_format


def unique_map(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    """A decoded map, refusing a key given twice (json and msgpack would silently keep the last)."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        twice = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise bad_request(f"body: key {twice!r} given twice in one map")
    return out


def load_body(body: bytes, fmt: str) -> dict[str, Any]:
    """Parse a request body into a map, or 400 naming the format (or the key given twice)."""
    try:
        obj = msgpack.unpackb(body, raw=False, object_pairs_hook=unique_map) if fmt == MSGPACK else json.loads(body, object_pairs_hook=unique_map)
    except ApiError:
        raise
    except Exception as exc:  # msgpack and json raise several types for malformed input
        raise bad_request(f"body: not valid {'msgpack' if fmt == MSGPACK else 'JSON'} ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise bad_request(f"body: expected a map with 'inputs' and optional 'parameters', got {type(obj).__name__}")
    return obj


def request_parts(body: dict[str, Any]) -> tuple[object, object]:
    """A v1 request's `inputs` and `parameters`; any other top-level key is a 400."""
    extra = sorted(map(str, set(body) - {"inputs", "parameters"}))  # msgpack keys may be bytes too
    if extra:
        raise bad_request(f"body.{extra[0]}: unknown key; a request has 'inputs' and optional 'parameters'")
    return body.get("inputs"), body.get("parameters")


def dump_body(obj: dict[str, Any], fmt: str) -> bytes:
    """Serialize a response map (its tensors already encoded for `fmt`)."""
    return msgpack.packb(obj, use_bin_type=True) if fmt == MSGPACK else json.dumps(obj, separators=(",", ":")).encode()


def checked_nbytes(field: str, dtype: object, shape: object, max_bytes: int) -> tuple[np.dtype, tuple[int, ...], int]:
    """Validate a declared dtype and shape and return (dtype, shape, nbytes) without allocating anything."""
    if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
        raise unprocessable(f"{field}.dtype: expected one of {', '.join(WIRE_DTYPES)}, got {dtype!r}")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_RANK:
        raise bad_request(f"{field}.shape: expected a list of at most {MAX_RANK} dimensions, got {shape!r}")
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise bad_request(f"{field}.shape: dimensions must be non-negative integers, got {list(shape)}")
    wire = WIRE_DTYPES[dtype]
    extent = wire.itemsize * math.prod(max(d, 1) for d in shape)  # Python ints: no overflow; a 0 dim hides no absurd other
    if extent > max_bytes:
        raise ApiError(413, f"{field}.shape: {list(shape)} {dtype} declares up to {extent} bytes, over the limit of {max_bytes}")
    return wire, tuple(shape), wire.itemsize * math.prod(shape)


def array_from_buffer(field: str, dtype: np.dtype, shape: tuple[int, ...], nbytes: int, buf: bytes | memoryview) -> np.ndarray:
    """A read-only array view over `buf` once its length matches the declared header."""
    if len(buf) != nbytes:
        raise bad_request(f"{field}.data: {len(buf)} bytes, but shape {list(shape)} {dtype.name} needs {nbytes}")
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape)
    arr.flags.writeable = False  # a shared-memory view must never be written by the server
    return arr


def tensor_buffer(field: str, tensor: dict[str, Any], nbytes: int, shm: Lease | None = None) -> bytes | memoryview:
    """The raw bytes of a tensor: a msgpack bin, base64 text, or `nbytes` at `offset` of region `shm` (a view)."""
    if "shm" in tensor:
        if "data" in tensor:
            raise bad_request(f"{field}: give data or shm, not both")
        offset = count(f"{field}.offset", tensor.get("offset", 0), 0)
        return (shm or Lease(None)).view(f"{field}.shm", tensor["shm"], offset, nbytes)
    data = tensor.get("data")
    if isinstance(data, (bytes, bytearray)):
        return data
    if isinstance(data, str):
        try:
            return base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise bad_request(f"{field}.data: not valid base64") from None
    raise bad_request(f"{field}.data: expected bytes (msgpack bin) or base64 text, got {type(data).__name__}")


def array_from_list(field: str, values: list) -> np.ndarray:
    """A nested list of numbers as float64 (the model API casts it to the graph's dtype)."""
    try:
        arr = np.array(values)
    except ValueError:
        raise unprocessable(f"{field}: nested list is ragged (rows of different lengths)") from None
    if arr.dtype.kind not in "iuf" or arr.ndim > MAX_RANK:
        raise unprocessable(f"{field}: nested list must hold only numbers, at most {MAX_RANK} levels deep")
    return arr.astype(LIST_DTYPE, copy=False)


def decode_tensor(field: str, tensor: object, max_bytes: int, shm: Lease | None = None) -> np.ndarray:
    """One wire tensor -> numpy: a typed `{"dtype", "shape", "data" | "shm"}` map or a nested list of numbers."""
    if isinstance(tensor, list):
        return array_from_list(field, tensor)
    if not isinstance(tensor, dict):
        raise bad_request(f"{field}: expected a tensor map {{dtype, shape, data}} or a nested list, got {type(tensor).__name__}")
    missing = [k for k in ("dtype", "shape", "shm" if "shm" in tensor else "data") if k not in tensor]
    if missing:
        raise bad_request(f"{field}: tensor map lacks {', '.join(missing)}")
    limit = max_bytes if "shm" not in tensor else 1 << 62  # a region bounds what is read from it, not the body limit
    dtype, shape, nbytes = checked_nbytes(field, tensor["dtype"], tensor["shape"], limit)
    return array_from_buffer(field, dtype, shape, nbytes, tensor_buffer(field, tensor, nbytes, shm))


def decode_inputs(inputs: object, max_bytes: int, shm: Lease | None = None) -> dict[str, np.ndarray]:
    """The request's `inputs` map -> arrays by name (shared-memory inputs read through the request's lease)."""
    if not isinstance(inputs, dict) or not inputs:
        raise bad_request("inputs: expected a non-empty map of input name -> tensor")
    return {str(name): decode_tensor(f"inputs.{name}", tensor, max_bytes, shm) for name, tensor in inputs.items()}


def encode_tensor(array: np.ndarray, fmt: str) -> dict[str, Any]:
    """numpy -> wire tensor: bytes in msgpack, base64 text in JSON."""
    arr = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    data = memoryview(arr.reshape(-1)).cast("B")  # no copy: msgpack and base64 read the array's own bytes
    return {"dtype": arr.dtype.name, "shape": list(arr.shape), "data": data if fmt == MSGPACK else base64.b64encode(data).decode()}


def decode_outputs(outputs: dict[str, Any]) -> dict[str, np.ndarray]:
    """A response's `outputs` map (msgpack or JSON) -> arrays: what clients use."""
    return {name: decode_tensor(f"outputs.{name}", t, max_bytes=1 << 62).copy() for name, t in outputs.items()}
