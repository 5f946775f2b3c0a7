"""ModelInfer <-> the arrays and parameters the V2 HTTP route builds, through the same checks (`service.kserve`).

Each input becomes the JSON header entry the HTTP decoder reads, its raw bytes that entry's binary tail, so
both protocols accept and refuse alike and name the same fields. Parameters arrive as InferParameter values;
`outputs` (a list over HTTP) is a comma-separated string here, or the request's requested outputs. Output
regions are checked and leased as the request is decoded, before any inference, as the HTTP decoder does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service import kserve
from service.errors import bad_request
from service.grpc.messages import ModelInferResponse
from service.grpc.wire import join_response
from service.shm import Lease

TYPED = {"FP32": "fp32_contents", "UINT8": "uint_contents", "INT64": "int64_contents"}  # FP16 travels raw only


def parameter_value(param: Any) -> bool | int | float | str | None:
    """An InferParameter's one value (None when none is set)."""
    choice = param.WhichOneof("parameter_choice")
    return None if choice is None else getattr(param, choice)


def _parameters(params: Any) -> dict[str, Any]:
    return {key: parameter_value(p) for key, p in params.items()}


def _typed(tensor: Any) -> list:
    """The typed contents of an input sent without raw bytes."""
    field = TYPED.get(tensor.datatype)
    if field is None:
        return []  # the shared check below names the datatype (FP16 must be raw, others are unknown)
    return list(getattr(tensor.contents, field))


def decode(request: Any, raws: list[memoryview], max_bytes: int, lease: Lease) -> kserve.InferRequest:
    """A ModelInferRequest (raw tensors split off) -> the InferRequest the HTTP decoder makes of the same call."""
    if not request.inputs:
        raise bad_request("inputs: expected a non-empty list")
    arrays: dict[str, np.ndarray] = {}
    used = 0
    for i, tensor in enumerate(request.inputs):
        params = _parameters(tensor.parameters)
        spec: dict[str, Any] = {
            "name": tensor.name,
            "datatype": tensor.datatype,
            "shape": list(tensor.shape),
            "parameters": params,
        }
        tail = memoryview(b"")
        if "shared_memory_region" not in params and raws:  # raw contents: one per input not in shared memory
            if used >= len(raws):
                raise bad_request(f"raw_input_contents: {len(raws)} entries, but inputs.{tensor.name} needs one too")
            tail, used = raws[used], used + 1
            params["binary_data_size"] = tail.nbytes
        elif "shared_memory_region" not in params:
            spec["data"] = _typed(tensor)
        name, array, _ = kserve._input(i, spec, tail, 0, max_bytes, lease)  # the HTTP decoder's per-input checks
        if name in arrays:
            raise bad_request(f"inputs.{name}: given twice")
        arrays[name] = array
    if used != len(raws):
        raise bad_request(f"raw_input_contents: {len(raws)} entries for {used} inputs that take raw contents")
    return _request(request, arrays, lease)


def _request(request: Any, arrays: dict[str, np.ndarray], lease: Lease) -> kserve.InferRequest:
    """The parameters and requested outputs, as the HTTP decoder reads them from the JSON header; each output
    region checked (registered, writable, the range inside it) and leased now."""
    parameters = _parameters(request.parameters)
    _, timeout_s = kserve._standard_parameters(parameters)  # the HTTP decoder's checks of Triton's parameters
    model_params = {k: v for k, v in parameters.items() if k not in kserve.STANDARD}
    if isinstance(model_params.get("outputs"), str):
        model_params["outputs"] = [o.strip() for o in model_params["outputs"].split(",") if o.strip()]
    requested = [{"name": o.name, "parameters": _parameters(o.parameters)} for o in request.outputs] or None
    outputs, placed = kserve._outputs(requested, True)
    kserve.reserve_outputs(placed, lease)
    return kserve.InferRequest(request.id or None, arrays, model_params, outputs, True, placed, timeout_s)


def _set(param: Any, value: object) -> None:
    if isinstance(value, bool):
        param.bool_param = value
    elif isinstance(value, int):
        param.int64_param = value
    elif isinstance(value, float):
        param.double_param = value
    else:
        param.string_param = str(value)


def encode(
    model: str, request: kserve.InferRequest, arrays: dict[str, np.ndarray], timing: dict[str, float], lease: Lease
) -> bytes:
    """The serialized ModelInferResponse: raw outputs first (in order), outputs placed in shared memory after them."""
    reply = ModelInferResponse(model_name=model, model_version="1", id=request.id or "")
    for key, value in timing.items():
        reply.parameters[key].double_param = value
    raws, placed = [], []
    for name, array in arrays.items():
        arr = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
        entry = {"name": name, "datatype": kserve.NUMPY_TO_V2[arr.dtype.name], "shape": list(arr.shape)}
        if name in request.placed:
            placed.append((entry, kserve._place(name, arr, request.placed[name], lease)))
        else:
            reply.outputs.add(**entry)
            raws.append(memoryview(arr.reshape(-1)).cast("B"))
    for entry, params in placed:  # after the raw ones: a client pairs raw_output_contents[i] with outputs[i]
        out = reply.outputs.add(**entry)
        for key, value in params.items():
            _set(out.parameters[key], value)
    return join_response(reply.SerializeToString(), raws)
