"""The KServe V2 / Open Inference Protocol codec with the binary tensor data extension (no FastAPI here).

A request body is a JSON header, optionally followed by the inputs' raw bytes; the header's length then
comes in `Inference-Header-Content-Length`. Responses are built the same way, so `tritonclient.http`
reads them unchanged. With the system shared-memory extension an input (or a requested output) names a
registered region, offset and byte size instead of carrying data (`service.shm`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from model.contract import V2_HEADER
from service import codec
from service.engine import TensorSpec
from service.errors import bad_request, unprocessable
from service.shm import Lease
from service.shm_region import count

V2_TO_NUMPY = {"FP32": "float32", "FP16": "float16", "UINT8": "uint8", "INT64": "int64"}
NUMPY_TO_V2 = {v: k for k, v in V2_TO_NUMPY.items()}
STANDARD = ("binary_data_output", "priority", "timeout")  # Triton's request parameters that are not the model's
SEQUENCE = ("sequence_id", "sequence_start", "sequence_end")  # stateful models only: every request here stands alone
HEADER_LENGTH = V2_HEADER  # the routes read and write the header under this name


@dataclass(frozen=True)
class InferRequest:
    """A parsed V2 infer request: arrays, model parameters, which outputs in which form."""

    id: str | None
    arrays: dict[str, np.ndarray]
    parameters: dict[str, Any]
    outputs: dict[str, bool] | None  # name -> binary, None: all default outputs
    binary_default: bool
    placed: dict[str, ShmRange] = field(default_factory=dict)  # outputs to write into shared memory
    timeout_s: float | None = None  # the request's own deadline (its `timeout` parameter), None: the server's


@dataclass(frozen=True)
class ShmRange:
    """`byte_size` bytes at `offset` of the registered region `region` (from a tensor's parameters)."""

    region: object
    offset: int
    byte_size: int

    @classmethod
    def parse(cls, field: str, params: dict[str, Any]) -> ShmRange:
        return cls(
            params["shared_memory_region"],
            count(f"{field}.shared_memory_offset", params.get("shared_memory_offset", 0), 0),
            count(f"{field}.shared_memory_byte_size", params.get("shared_memory_byte_size"), 0),
        )


def ascii_count(text: str) -> bool:
    """Whether a header value is a length `int` can read cheaply: 1 to 19 ASCII digits (`str.isdigit` alone takes
    superscripts such as '\\xb2', which `int` refuses, and `int` refuses more than 4300 digits)."""
    return 0 < len(text) < 20 and text.isascii() and text.isdigit()


def _header(body: bytes, header_length: str | None) -> tuple[dict[str, Any], memoryview]:
    """Split the JSON header from the binary tail."""
    if header_length is None:
        split = len(body)
    elif not ascii_count(header_length) or int(header_length) > len(body):
        given = header_length if len(header_length) <= 40 else header_length[:40] + "..."  # never echo a flood
        raise bad_request(f"{HEADER_LENGTH}: {given!r} is not a length within the {len(body)}-byte body")
    else:
        split = int(header_length)
    try:
        header = codec.load_json(body if split == len(body) else body[:split])  # a JSON-only body: no copy
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise bad_request(f"body: the inference header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise bad_request("body: the inference header must be a JSON object")
    return header, memoryview(body)[split:]


def _input(
    index: int, spec: object, tail: memoryview, offset: int, max_bytes: int, shm: Lease | None
) -> tuple[str, np.ndarray, int]:
    """One input of the header -> (name, array, new offset into the binary tail)."""
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise bad_request(f"inputs[{index}]: expected an object with name, shape, datatype")
    name = spec["name"]
    field = f"inputs.{name}"
    datatype = spec.get("datatype")
    if not isinstance(datatype, str) or datatype not in V2_TO_NUMPY:
        raise unprocessable(f"{field}.datatype: expected one of {', '.join(V2_TO_NUMPY)}, got {datatype!r}")
    params = spec.get("parameters") or {}
    if not isinstance(params, dict):
        raise bad_request(f"{field}.parameters: expected an object")
    in_shm = "shared_memory_region" in params
    if in_shm:
        codec.known_inputs([name])  # before its region is read (gRPC decodes input by input)
    dtype, shape, nbytes = codec.checked_nbytes(
        field, V2_TO_NUMPY[datatype], spec.get("shape"), 1 << 62 if in_shm else max_bytes
    )
    if in_shm:  # read from the region: no bytes in the body
        where = ShmRange.parse(f"{field}.parameters", params)
        if where.byte_size != nbytes:
            raise bad_request(
                f"{field}.parameters.shared_memory_byte_size: {where.byte_size} bytes, "
                f"but shape {list(shape)} {datatype} needs {nbytes}"
            )
        view = (shm or Lease(None)).read(f"{field}.parameters.shared_memory_region", where.region, where.offset, nbytes)
        return name, codec.array_from_buffer(field, dtype, shape, nbytes, view), offset
    if "binary_data_size" in params:
        size = params["binary_data_size"]
        if not isinstance(size, int) or isinstance(size, bool) or size < 0 or offset + size > len(tail):
            raise bad_request(
                f"{field}.parameters.binary_data_size: {size!r} does not fit the {len(tail) - offset} binary bytes left"
            )
        return name, codec.array_from_buffer(field, dtype, shape, nbytes, tail[offset : offset + size]), offset + size
    data = spec.get("data")
    if not isinstance(data, list):
        raise bad_request(f"{field}.data: expected a list of numbers or parameters.binary_data_size")
    values, _ = codec.flat_numbers(f"{field}.data", data, integers=dtype.kind in "iu")  # as strict as v1's lists
    if len(values) * dtype.itemsize != nbytes:
        need = nbytes // dtype.itemsize
        raise bad_request(f"{field}.data: {len(values)} values, but shape {list(shape)} needs {need}")
    return name, codec.numbers_array(f"{field}.data", values, dtype).reshape(shape), offset


def _dict(value: object) -> dict:
    return value if isinstance(value, dict) else {}


def parse_infer(body: bytes, header_length: str | None, max_bytes: int, shm: Lease | None = None) -> InferRequest:
    """A V2 infer body (JSON header + binary tail) -> arrays and parameters, every size checked.

    Shared-memory inputs are read via `shm`.
    """
    header, tail = _header(body, header_length)
    inputs = header.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise bad_request("inputs: expected a non-empty list")
    if any(isinstance(s, dict) and "shared_memory_region" in _dict(s.get("parameters")) for s in inputs):
        codec.known_inputs([s.get("name") for s in inputs if isinstance(s, dict)])  # before any region is read
    arrays, offset = {}, 0
    for i, spec in enumerate(inputs):
        name, array, offset = _input(i, spec, tail, offset, max_bytes, shm)
        if name in arrays:
            raise bad_request(f"inputs.{name}: given twice")
        arrays[name] = array
    if offset != len(tail):
        raise bad_request(f"body: {len(tail) - offset} binary bytes after the last input's binary_data_size")
    parameters = header.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise bad_request("parameters: expected an object")
    binary_default, timeout_s = _standard_parameters(parameters)
    model_params = {k: v for k, v in parameters.items() if k not in STANDARD}  # the model API refuses unknown ones
    outputs, placed = _outputs(header.get("outputs"), binary_default)
    reserve_outputs(placed, shm or Lease(None))
    return InferRequest(header.get("id"), arrays, model_params, outputs, binary_default, placed, timeout_s)


def reserve_outputs(placed: dict[str, ShmRange], lease: Lease) -> None:
    """Check and lease each output region now, at parse, before any inference (HTTP and gRPC decoders alike)."""
    for name, where in placed.items():
        lease.reserve(f"outputs.{name}.parameters.shared_memory_region", where.region, where.offset, where.byte_size)


def _standard_parameters(parameters: dict[str, Any]) -> tuple[bool, float | None]:
    """Triton's request parameters: (binary_data_output, the timeout in seconds or None); sequences refused.

    `timeout` is in microseconds, as Triton's (0: none); `priority` is accepted and ignored (one queue per model).
    """
    sequence = [k for k in SEQUENCE if k in parameters]
    if sequence:
        raise bad_request(f"parameters.{sequence[0]}: sequences are not supported; every request stands alone")
    binary = parameters.get("binary_data_output", False)
    if not isinstance(binary, bool):
        raise bad_request(f"parameters.binary_data_output: expected true or false, got {binary!r}")
    count("parameters.priority", parameters.get("priority", 0), 0)
    timeout_us = count("parameters.timeout", parameters.get("timeout", 0), 0)
    return binary, timeout_us / 1e6 if timeout_us else None


def _outputs(outputs: object, binary_default: bool) -> tuple[dict[str, bool] | None, dict[str, ShmRange]]:
    """The requested outputs, each with whether it travels as binary, and those to place in shared memory."""
    if outputs is None:
        return None, {}
    if not isinstance(outputs, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in outputs
    ):
        raise bad_request("outputs: expected a list of objects with a name")
    params = {o["name"]: o.get("parameters") or {} for o in outputs}
    if not all(isinstance(p, dict) for p in params.values()):
        raise bad_request("outputs: parameters must be objects")
    placed = {n: ShmRange.parse(f"outputs.{n}.parameters", p) for n, p in params.items() if "shared_memory_region" in p}
    return {n: bool(p.get("binary_data", binary_default)) for n, p in params.items()}, placed


def _place(name: str, arr: np.ndarray, where: ShmRange, shm: Lease | None) -> dict[str, Any]:
    """Write one output into its region (checked against the requested size); its header parameters."""
    field = f"outputs.{name}.parameters"
    if arr.nbytes > where.byte_size:
        raise bad_request(
            f"{field}.shared_memory_byte_size: {where.byte_size} bytes, "
            f"but the output {list(arr.shape)} {NUMPY_TO_V2[arr.dtype.name]} needs {arr.nbytes}"
        )
    (shm or Lease(None)).write(f"{field}.shared_memory_region", where.region, where.offset, arr)
    placed = {"shared_memory_region": where.region, "shared_memory_byte_size": arr.nbytes}
    return placed | ({"shared_memory_offset": where.offset} if where.offset else {})


def build_infer_response(
    model: str, request: InferRequest, arrays: dict[str, np.ndarray], timing: dict[str, float], shm: Lease | None = None
) -> tuple[bytes, int | None]:
    """The response body and its JSON header length (None when no output is binary).

    Outputs placed in shared memory are written to their regions.
    """
    binary = request.outputs or {}
    header_outputs, tails = [], []
    for name, array in arrays.items():
        arr = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
        out: dict[str, Any] = {"name": name, "datatype": NUMPY_TO_V2[arr.dtype.name], "shape": list(arr.shape)}
        if name in request.placed:
            out["parameters"] = _place(name, arr, request.placed[name], shm)
        elif binary.get(name, request.binary_default):
            out["parameters"] = {"binary_data_size": arr.nbytes}
            tails.append(memoryview(arr.reshape(-1)).cast("B"))  # no copy until the one join below
        else:
            out["data"] = arr.reshape(-1)  # orjson writes the array itself: no Python list of floats
        header_outputs.append(out)
    reply: dict[str, Any] = {"model_name": model, "model_version": "1", "outputs": header_outputs, "parameters": timing}
    if request.id is not None:
        reply["id"] = request.id
    head = orjson.dumps(reply, option=orjson.OPT_SERIALIZE_NUMPY)
    return (b"".join([head, *tails]), len(head)) if tails else (head, None)


def tensor_metadata(spec: TensorSpec) -> dict[str, Any]:
    """A V2 metadata entry: name, datatype, shape with -1 for dynamic axes."""
    return {
        "name": spec.name,
        "datatype": NUMPY_TO_V2[spec.dtype],
        "shape": [-1 if d is None else d for d in spec.shape],
    }
