"""The KServe V2 / Open Inference Protocol over HTTP, with the binary tensor data extension (no FastAPI here).

A request body is a JSON header, optionally followed by the inputs' raw bytes; the header's length then comes in
`Inference-Header-Content-Length`. Responses are built the same way, so `tritonclient.http` reads them unchanged.
With the system shared-memory extension an input (or a requested output) names a registered region, offset and
byte size instead of carrying data (`service.shm`). `decode_input`, `requested_outputs`, `standard_parameters` and
`place` are the checks and writes that the gRPC codec (service/protocol/grpc.py) shares.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from model.contract import V2_HEADER
from service import codec
from service.asgi import ascii_count
from service.dtypes import NUMPY_TO_V2, V2_TO_NUMPY
from service.engine import TensorSpec
from service.errors import ApiError, bad_request, unprocessable
from service.protocol.request import Parameters, Request, ShmRange
from service.shm import Lease
from service.shm_region import count

# Triton's request parameters that are not the model's; tritonclient's C++ gRPC client (perf_analyzer) sends the last
# on every call, for decoupled models: ours answer once, so it changes nothing
STANDARD = ("binary_data_output", "priority", "timeout", "triton_enable_empty_final_response")
SEQUENCE = ("sequence_id", "sequence_start", "sequence_end")  # stateful models only: every request here stands alone
HEADER_LENGTH = V2_HEADER  # the routes read and write the header under this name
NO_BYTES = memoryview(b"")


def _header(body: bytes | bytearray, header_length: str | None) -> tuple[dict[str, Any], memoryview]:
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


def in_shm(params: dict[str, Any]) -> bool:
    return "shared_memory_region" in params


def decode_input(
    name: str,
    datatype: object,
    shape: object,
    params: dict[str, Any],
    max_bytes: int,
    lease: Lease,
    raw: memoryview | None = None,
    data: object = None,
) -> np.ndarray:
    """One input of either protocol -> its array: read from shared memory (`params` name a region), viewed in `raw`
    (a binary tail or gRPC raw contents) or built from `data` (JSON numbers, gRPC typed contents), every size
    checked against the declared datatype and shape first."""
    field = f"inputs.{name}"
    if not isinstance(datatype, str) or datatype not in V2_TO_NUMPY:
        raise unprocessable(f"{field}.datatype: expected one of {', '.join(V2_TO_NUMPY)}, got {datatype!r}")
    shared = in_shm(params)
    if shared:
        codec.known_inputs([name])  # before its region is read
    dtype, dims, nbytes = codec.checked_nbytes(field, V2_TO_NUMPY[datatype], shape, 1 << 62 if shared else max_bytes)
    if shared:  # read from the region: no bytes in the body
        where = ShmRange.parse(f"{field}.parameters", params)
        if where.byte_size != nbytes:
            raise bad_request(
                f"{field}.parameters.shared_memory_byte_size: {where.byte_size} bytes, "
                f"but shape {list(dims)} {datatype} needs {nbytes}"
            )
        view = lease.read(f"{field}.parameters.shared_memory_region", where.region, where.offset, nbytes)
        return codec.array_from_buffer(field, dtype, dims, nbytes, view)
    if raw is not None:
        return codec.array_from_buffer(field, dtype, dims, nbytes, raw)
    if not isinstance(data, list):
        raise bad_request(f"{field}.data: expected a list of numbers or parameters.binary_data_size")
    values, _ = codec.flat_numbers(f"{field}.data", data, integers=dtype.kind in "iu")  # as strict as v1's lists
    if len(values) * dtype.itemsize != nbytes:
        raise bad_request(
            f"{field}.data: {len(values)} values, but shape {list(dims)} needs {nbytes // dtype.itemsize}"
        )
    return codec.numbers_array(f"{field}.data", values, dtype).reshape(dims)


def _dict(value: object) -> dict:
    return value if isinstance(value, dict) else {}


def _inputs(inputs: object, tail: memoryview, max_bytes: int, lease: Lease) -> dict[str, np.ndarray]:
    """The header's inputs -> arrays, binary tails taken in order; every name known before any region is read."""
    if not isinstance(inputs, list) or not inputs:
        raise bad_request("inputs: expected a non-empty list")
    if any(isinstance(s, dict) and in_shm(_dict(s.get("parameters"))) for s in inputs):
        codec.known_inputs([s.get("name") for s in inputs if isinstance(s, dict)])
    arrays, offset = {}, 0
    for i, spec in enumerate(inputs):
        if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
            raise bad_request(f"inputs[{i}]: expected an object with name, shape, datatype")
        name, params = spec["name"], spec.get("parameters") or {}
        if not isinstance(params, dict):
            raise bad_request(f"inputs.{name}.parameters: expected an object")
        raw = None
        if not in_shm(params) and "binary_data_size" in params:
            size = params["binary_data_size"]
            if not isinstance(size, int) or isinstance(size, bool) or size < 0 or offset + size > len(tail):
                raise bad_request(
                    f"inputs.{name}.parameters.binary_data_size: {size!r} does not fit the "
                    f"{len(tail) - offset} binary bytes left"
                )
            raw, offset = tail[offset : offset + size], offset + size
        array = decode_input(
            name, spec.get("datatype"), spec.get("shape"), params, max_bytes, lease, raw, spec.get("data")
        )
        if name in arrays:
            raise bad_request(f"inputs.{name}: given twice")
        arrays[name] = array
    if offset != len(tail):
        raise bad_request(f"body: {len(tail) - offset} binary bytes after the last input's binary_data_size")
    return arrays


def from_v2(
    body: bytes | bytearray, header_length: str | None, model: Parameters, max_bytes: int, lease: Lease | None = None
) -> Request:
    """A V2 infer body (JSON header + binary tail) -> its Request, every size checked; shared-memory inputs read and
    output regions leased through `lease`."""
    lease = lease if lease is not None else Lease(None)  # no registry: a region named is a 400
    header, tail = _header(body, header_length)
    arrays = _inputs(header.get("inputs"), tail, max_bytes, lease)
    parameters = header.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise bad_request("parameters: expected an object")
    binary_default, timeout_s, priority = standard_parameters(parameters)
    outputs = header_outputs(header.get("outputs"))
    binary, placed = requested_outputs(outputs, binary_default, lease)
    model_params = {k: v for k, v in parameters.items() if k not in STANDARD}
    try:
        params = model.parse_parameters(model_params, list(binary) if outputs is not None else None)
    except ApiError as exc:
        exc.request_id = header.get("id")  # the access line names the request refused
        raise
    return Request(
        arrays,
        params,
        id=header.get("id"),
        timeout_s=timeout_s,
        priority=priority,
        binary=binary,
        binary_default=binary_default,
        placed=placed,
    )


def standard_parameters(parameters: dict[str, Any]) -> tuple[bool, float | None, int]:
    """Triton's request parameters: (binary_data_output, the timeout in seconds or None, priority); sequences
    refused. `timeout` is in microseconds, as Triton's (0: none); `priority` 0 is the default level, 1 the highest."""
    sequence = [k for k in SEQUENCE if k in parameters]
    if sequence:
        raise bad_request(f"parameters.{sequence[0]}: sequences are not supported; every request stands alone")
    binary = parameters.get("binary_data_output", False)
    for flag in ("binary_data_output", "triton_enable_empty_final_response"):
        if not isinstance(parameters.get(flag, False), bool):
            raise bad_request(f"parameters.{flag}: expected true or false, got {parameters[flag]!r}")
    priority = count("parameters.priority", parameters.get("priority", 0), 0)
    timeout_us = count("parameters.timeout", parameters.get("timeout", 0), 0)
    return binary, timeout_us / 1e6 if timeout_us else None, priority


def header_outputs(outputs: object) -> list[tuple[str, dict[str, Any]]] | None:
    """The V2 header's `outputs` list -> (name, parameters) of each (None: not given)."""
    if outputs is None:
        return None
    if not isinstance(outputs, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in outputs
    ):
        raise bad_request("outputs: expected a list of objects with a name")
    named = [(o["name"], o.get("parameters") or {}) for o in outputs]
    if not all(isinstance(p, dict) for _, p in named):
        raise bad_request("outputs: parameters must be objects")
    return named


def requested_outputs(
    outputs: list[tuple[str, dict[str, Any]]] | None, binary_default: bool, lease: Lease
) -> tuple[dict[str, bool], dict[str, ShmRange]]:
    """The requested outputs ((name, parameters) of each, None: not given), each with whether it travels as
    binary, and those to place in shared memory: each region checked (registered, writable, the range inside it)
    and leased now, before any inference."""
    if outputs is None:
        return {}, {}
    params = dict(outputs)
    placed = {n: ShmRange.parse(f"outputs.{n}.parameters", p) for n, p in params.items() if in_shm(p)}
    for name, where in placed.items():
        lease.reserve(f"outputs.{name}.parameters.shared_memory_region", where.region, where.offset, where.byte_size)
    return {n: bool(p.get("binary_data", binary_default)) for n, p in params.items()}, placed


def place(name: str, arr: np.ndarray, where: ShmRange, lease: Lease) -> dict[str, Any]:
    """Write one output into its region (checked against the requested size); its answer's parameters."""
    field = f"outputs.{name}.parameters"
    if arr.nbytes > where.byte_size:
        raise bad_request(
            f"{field}.shared_memory_byte_size: {where.byte_size} bytes, "
            f"but the output {list(arr.shape)} {NUMPY_TO_V2[arr.dtype.name]} needs {arr.nbytes}"
        )
    lease.write(f"{field}.shared_memory_region", where.region, where.offset, arr)
    placed = {"shared_memory_region": where.region, "shared_memory_byte_size": arr.nbytes}
    return placed | ({"shared_memory_offset": where.offset} if where.offset else {})


def little_endian(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))


def to_v2(
    model: str, request: Request, arrays: dict[str, np.ndarray], timing: dict[str, float], lease: Lease | None = None
) -> tuple[bytes, int | None]:
    """The response body and its JSON header length (None when no output is binary); outputs placed in shared
    memory are written to their regions."""
    lease = lease if lease is not None else Lease(None)
    header_outputs, tails = [], []
    for name, array in arrays.items():
        arr = little_endian(array)
        out: dict[str, Any] = {"name": name, "datatype": NUMPY_TO_V2[arr.dtype.name], "shape": list(arr.shape)}
        if name in request.placed:
            # no bytes in the body: tritonclient's C++ client reads binary_data_size of every output with parameters
            out["parameters"] = place(name, arr, request.placed[name], lease) | {"binary_data_size": 0}
        elif request.binary.get(name, request.binary_default):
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
