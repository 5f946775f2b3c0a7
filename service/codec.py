"""The v1 wire codec: msgpack or JSON bodies, tensors `{"dtype", "shape", "data"}` (little-endian, C order).

A tensor's bytes come from one place, `tensor_buffer`: inline msgpack bin, base64 text, or a range of a
registered shared-memory region (`{"dtype", "shape", "shm": REGION, "offset": N}`, copied out of it
through its descriptor: service/shm_region.py). Sizes are checked from the declared header before any array is
built. This module has no FastAPI in it; the client reuses it.
"""

from __future__ import annotations

import binascii
import json
import math
from itertools import chain
from typing import Any

import msgpack
import numpy as np
import orjson

from model.contract import INPUT_NAMES
from model.contract import WIRE_DTYPES as WIRE_DTYPE_NAMES
from service.errors import ApiError, bad_request, unprocessable
from service.shm import Lease
from service.shm_region import count

MSGPACK = "application/msgpack"
JSON = "application/json"
MEDIA_TYPES = {MSGPACK: MSGPACK, "application/x-msgpack": MSGPACK, JSON: JSON}
WIRE_DTYPES = {name: np.dtype(name).newbyteorder("<") for name in WIRE_DTYPE_NAMES}
MAX_RANK = 8
BASE64, LIST = "base64", "list"  # v1 JSON answers: tensors as base64 maps or nested lists
OUTPUT_FORMATS = (BASE64, LIST)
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
        for twice, _ in pairs:
            if twice in seen:
                break
            seen.add(twice)
        raise bad_request(f"body: key {twice!r} given twice in one map")
    return out


# -- structure bounds: what a valid request needs, so that no body can cost much more than its size ---------------
MAX_MAP_ITEMS = 2 * len(INPUT_NAMES)  # the largest map of a request is `inputs`: 9 names, and room to name a bad one
MAX_ARRAY_ITEMS = 2 * MAX_RANK  # msgpack arrays are shapes and output lists: tensors travel as bin
MAX_CONTAINERS = 8 * MAX_MAP_ITEMS  # maps and arrays in one body: a map and a shape per tensor, with room to spare
JSON_SCAN_BYTES = 256 << 10  # a JSON body smaller than this costs little whatever it holds: not scanned
JSON_MAX_ITEMS = 1 << 21  # values and lists in one JSON body: at <= 32 bytes each as Python objects, 64 MiB at most


class Bounded:
    """Decoder hooks that count the maps (and msgpack arrays) of one body and stop it past MAX_CONTAINERS."""

    def __init__(self) -> None:
        self.containers = 0

    def _count(self) -> None:
        self.containers += 1
        if self.containers > MAX_CONTAINERS:
            raise bad_request(
                f"body: more than {MAX_CONTAINERS} maps or arrays; a request has a few per tensor "
                "(in msgpack tensors travel as bin)"
            )

    def map(self, pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
        self._count()
        return unique_map(pairs)

    def array(self, items: list) -> list:
        self._count()
        return items


def load_msgpack(body: bytes | bytearray) -> object:
    """msgpack with every container bounded before it is built: a lying length fails at once, not after N items."""
    hooks = Bounded()
    try:
        return msgpack.unpackb(
            body,
            raw=False,
            object_pairs_hook=hooks.map,
            list_hook=hooks.array,
            max_map_len=MAX_MAP_ITEMS,
            max_array_len=MAX_ARRAY_ITEMS,
            max_ext_len=0,
        )
    except ValueError as exc:
        if "exceeds max_" in str(exc):  # msgpack's message names its own parameter: say what it means here
            raise bad_request(
                f"body: a msgpack map over {MAX_MAP_ITEMS} entries or array over {MAX_ARRAY_ITEMS} "
                f"items ({exc}); tensors travel as bin, nested lists are for JSON"
            ) from None
        raise


def load_json(body: bytes | bytearray) -> object:  # json.loads takes no memoryview
    """JSON within the bounds: values and lists counted from the bytes before the parse, maps during it."""
    check_json_size(body)
    return json.loads(body, object_pairs_hook=Bounded().map)


def check_json_size(body: bytes | bytearray | memoryview) -> None:
    """Count the values and lists a large JSON body can build, from its bytes, before it is parsed (413 past).

    Every value after a container's first needs a comma and every list a bracket (the parser bounds the
    depth), so `,` and `[` bound them, in two vectorised passes over the bytes; maps are counted by the hook.
    """
    if len(body) < JSON_SCAN_BYTES:
        return
    raw, items = np.frombuffer(body, np.uint8), 0
    for start in range(0, raw.size, JSON_SCAN_BYTES):  # by blocks: the comparisons' temporaries stay small
        block = raw[start : start + JSON_SCAN_BYTES]
        items += int(np.count_nonzero(block == ord(","))) + int(np.count_nonzero(block == ord("[")))
    if items > JSON_MAX_ITEMS:
        raise ApiError(
            413,
            f"body: {items} JSON values and lists, over the {JSON_MAX_ITEMS} one body may hold; "
            "send large tensors as base64 (v1), binary data (V2) or msgpack",
        )


def flat_numbers(field: str, values: list, integers: bool = False) -> tuple[list, tuple[int, ...]]:
    """A nested list's numbers in C order and its shape, checked level by level before any array is built.

    Rows of one length, at most MAX_RANK levels, numbers only: no strings, null or bools (numpy would make
    True a 1), and integers only where `integers` (numpy would make 1.7 a 1).
    """
    shape, level = [len(values)], values
    while level and type(level[0]) is list:
        if set(map(type, level)) != {list}:
            raise unprocessable(f"{field}: nested list mixes lists and numbers at depth {len(shape)}")
        lengths = set(map(len, level))
        if len(lengths) != 1:
            raise unprocessable(f"{field}: nested list is ragged (rows of different lengths)")
        shape.append(lengths.pop())
        if len(shape) > MAX_RANK:
            raise unprocessable(f"{field}: nested list must hold only numbers, at most {MAX_RANK} levels deep")
        level = list(chain.from_iterable(level))
    wrong = set(map(type, level)) - ({int} if integers else {int, float})
    if wrong:
        found = ", ".join(sorted(t.__name__ for t in wrong))
        raise unprocessable(f"{field}: expected only {'integers' if integers else 'numbers'}, found {found}")
    return level, tuple(shape)


def numbers_array(field: str, values: list, dtype: np.dtype) -> np.ndarray:
    """Checked numbers (`flat_numbers`) as a 1-D array of `dtype`; integers must fit it."""
    arr = np.array(values)  # int64 or float64; object for integers past 64 bits
    if arr.dtype.kind not in "iuf":
        raise unprocessable(f"{field}: a number is past the 64-bit range")
    if dtype.kind in "iu" and arr.size:
        info = np.iinfo(dtype)
        if arr.min() < info.min or arr.max() > info.max:
            raise unprocessable(f"{field}: integers must lie in [{info.min}, {info.max}] for {dtype.name}")
    return arr.astype(dtype, copy=False)


def load_body(body: bytes | bytearray, fmt: str) -> dict[str, Any]:
    """Parse a request body into a map within the structure bounds, or 400 naming the format (or the bound)."""
    try:
        if fmt == MSGPACK:
            obj = load_msgpack(body)
        else:
            obj = load_json(body)
    except ApiError:
        raise
    except Exception as exc:  # msgpack and json raise several types for malformed input
        raise bad_request(
            f"body: not valid {'msgpack' if fmt == MSGPACK else 'JSON'} ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(obj, dict):
        raise bad_request(f"body: expected a map with 'inputs' and optional 'parameters', got {type(obj).__name__}")
    return obj


def body_too_large(size: int | None, limit: int) -> ApiError:
    """The 413 for a body past the limit: the setting to raise, by how much, and the cheaper way (float16 bev)."""
    need = f"{size} bytes, " if size is not None else ""
    hint = f"; raise it to at least {size}" if size is not None else ""
    return ApiError(
        413,
        f"body: {need}over max_body_bytes={limit} (PLANS_MAX_BODY_BYTES){hint}, "
        "or send bev as float16 (half its bytes)",
    )


def request_parts(body: dict[str, Any]) -> tuple[object, object]:
    """A v1 request's `inputs` and `parameters`; any other top-level key is a 400."""
    extra = sorted(map(str, set(body) - {"inputs", "parameters"}))  # msgpack keys may be bytes too
    if extra:
        raise bad_request(f"body.{extra[0]}: unknown key; a request has 'inputs' and optional 'parameters'")
    return body.get("inputs"), body.get("parameters")


def dump_body(obj: dict[str, Any], fmt: str) -> bytes:
    """Serialize a response map (its tensors already encoded for `fmt`)."""
    return msgpack.packb(obj, use_bin_type=True) if fmt == MSGPACK else orjson.dumps(obj)


def checked_nbytes(field: str, dtype: object, shape: object, max_bytes: int) -> tuple[np.dtype, tuple[int, ...], int]:
    """Validate a declared dtype and shape and return (dtype, shape, nbytes) without allocating anything."""
    if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
        raise unprocessable(f"{field}.dtype: expected one of {', '.join(WIRE_DTYPES)}, got {dtype!r}")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_RANK:
        raise bad_request(f"{field}.shape: expected a list of at most {MAX_RANK} dimensions, got {shape!r}")
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise bad_request(f"{field}.shape: dimensions must be non-negative integers, got {list(shape)}")
    wire = WIRE_DTYPES[dtype]
    extent = wire.itemsize * math.prod(
        max(d, 1) for d in shape
    )  # Python ints: no overflow; a 0 dim hides no absurd other
    if extent > max_bytes:
        raise ApiError(
            413,
            f"{field}.shape: {list(shape)} {dtype} declares up to {extent} bytes, "
            f"over PLANS_MAX_BODY_BYTES={max_bytes}",
        )
    return wire, tuple(shape), wire.itemsize * math.prod(shape)


def array_from_buffer(
    field: str, dtype: np.dtype, shape: tuple[int, ...], nbytes: int, buf: bytes | bytearray | memoryview | np.ndarray
) -> np.ndarray:
    """A read-only array view over `buf` once its length matches the declared header."""
    if len(buf) != nbytes:
        raise bad_request(f"{field}.data: {len(buf)} bytes, but shape {list(shape)} {dtype.name} needs {nbytes}")
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape)
    arr.flags.writeable = False  # a shared-memory view must never be written by the server
    return arr


def tensor_buffer(
    field: str, tensor: dict[str, Any], nbytes: int, shm: Lease | None = None
) -> bytes | bytearray | memoryview | np.ndarray:
    """The raw bytes of a tensor: a msgpack bin, base64 text, or `nbytes` at `offset` of region `shm` (copied)."""
    if "shm" in tensor:
        if "data" in tensor:
            raise bad_request(f"{field}: give data or shm, not both")
        offset = count(f"{field}.offset", tensor.get("offset", 0), 0)
        return (shm or Lease(None)).read(f"{field}.shm", tensor["shm"], offset, nbytes)
    data = tensor.get("data")
    if isinstance(data, (bytes, bytearray)):
        return data
    if isinstance(data, str):
        try:
            return binascii.a2b_base64(data, strict_mode=True)  # one bytes object, which the array then views
        except (binascii.Error, ValueError):
            raise bad_request(f"{field}.data: not valid base64") from None
    raise bad_request(f"{field}.data: expected bytes (msgpack bin) or base64 text, got {type(data).__name__}")


def array_from_list(field: str, values: list, max_bytes: int) -> np.ndarray:
    """A nested list of numbers as float64 (the model API casts it to the graph's dtype), sized before it is built."""
    numbers, shape = flat_numbers(field, values)
    if len(numbers) * LIST_DTYPE.itemsize > max_bytes:
        raise ApiError(413, f"{field}: {len(numbers)} numbers, over the limit of {max_bytes} bytes as float64")
    return numbers_array(field, numbers, LIST_DTYPE).reshape(shape)


def decode_tensor(field: str, tensor: object, max_bytes: int, shm: Lease | None = None) -> np.ndarray:
    """One wire tensor -> numpy: a typed `{"dtype", "shape", "data" | "shm"}` map or a nested list of numbers."""
    if isinstance(tensor, list):
        return array_from_list(field, tensor, max_bytes)
    if not isinstance(tensor, dict):
        raise bad_request(
            f"{field}: expected a tensor map {{dtype, shape, data}} or a nested list, got {type(tensor).__name__}"
        )
    missing = [k for k in ("dtype", "shape", "shm" if "shm" in tensor else "data") if k not in tensor]
    if missing:
        raise bad_request(f"{field}: tensor map lacks {', '.join(missing)}")
    limit = max_bytes if "shm" not in tensor else 1 << 62  # a region bounds what is read from it, not the body limit
    dtype, shape, nbytes = checked_nbytes(field, tensor["dtype"], tensor["shape"], limit)
    return array_from_buffer(field, dtype, shape, nbytes, tensor_buffer(field, tensor, nbytes, shm))


def known_inputs(names: list[object]) -> None:
    """Every input name one of the contract's, and none given twice: checked before any shared-memory region is
    read, so that a request naming inputs no model takes costs nothing however large it says they are."""
    seen: list[object] = []
    for name in names:
        if name not in INPUT_NAMES:
            raise bad_request(f"inputs.{name}: unknown input; the inputs are {', '.join(INPUT_NAMES)}")
        if name in seen:
            raise bad_request(f"inputs.{name}: given twice")
        seen.append(name)


def decode_inputs(inputs: object, max_bytes: int, shm: Lease | None = None) -> dict[str, np.ndarray]:
    """The request's `inputs` map -> arrays by name (shared-memory inputs read through the request's lease, once
    every name is known to be an input)."""
    if not isinstance(inputs, dict) or not inputs:
        raise bad_request("inputs: expected a non-empty map of input name -> tensor")
    if any(isinstance(t, dict) and "shm" in t for t in inputs.values()):
        known_inputs(list(inputs))
    return {str(name): decode_tensor(f"inputs.{name}", tensor, max_bytes, shm) for name, tensor in inputs.items()}


def output_format(parameters: object, arrays: dict[str, np.ndarray]) -> tuple[object, str]:
    """Take the v1 `output_format` parameter out of `parameters` -> (the rest, BASE64 or LIST).

    Without it a JSON answer mirrors its request: nested lists when every input came as one (only a
    nested list decodes to float64), base64 tensors otherwise. Msgpack answers always carry bin tensors.
    """
    if not isinstance(parameters, dict) or "output_format" not in parameters:
        return parameters, LIST if all(a.dtype == LIST_DTYPE for a in arrays.values()) else BASE64
    rest = {k: v for k, v in parameters.items() if k != "output_format"}
    chosen = parameters["output_format"]
    if not isinstance(chosen, str) or chosen not in OUTPUT_FORMATS:
        raise bad_request(f"parameters.output_format: expected one of {', '.join(OUTPUT_FORMATS)}, got {chosen!r}")
    return rest, chosen


def encode_tensor(array: np.ndarray, fmt: str, output: str = BASE64) -> dict[str, Any] | list:
    """numpy -> wire tensor: bytes in msgpack, base64 text in JSON, or a nested list in JSON if `output` is LIST."""
    if fmt == JSON and output == LIST:
        return array.tolist()
    arr = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    data = memoryview(arr.reshape(-1)).cast("B")  # no copy: msgpack and base64 read the array's own bytes
    text = None if fmt == MSGPACK else binascii.b2a_base64(data, newline=False).decode("ascii")
    return {"dtype": arr.dtype.name, "shape": list(arr.shape), "data": data if text is None else text}


def decode_outputs(outputs: dict[str, Any]) -> dict[str, np.ndarray]:
    """A response's `outputs` map (msgpack or JSON) -> arrays: what clients use."""
    return {name: decode_tensor(f"outputs.{name}", t, max_bytes=1 << 62).copy() for name, t in outputs.items()}
