"""ModelInfer (the Open Inference Protocol over gRPC) <-> Request, through the V2 checks (`service.protocol.v2`).

Each input's raw bytes (split off by `service.grpc.wire` without copies) or typed contents go through the same
`decode_input` as a V2 HTTP input, so both protocols accept and refuse alike and name the same fields. Parameters
arrive as InferParameter values; `outputs` (a list over HTTP) is a comma-separated string here, or the request's
requested outputs; every output travels raw. Output regions are checked and leased as the request is decoded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.dtypes import GRPC_CONTENTS, NUMPY_TO_V2
from service.errors import bad_request
from service.grpc.messages import ModelInferResponse
from service.grpc.wire import join_response
from service.protocol import v2
from service.protocol.request import Parameters, Request
from service.shm import Lease


def parameter_value(param: Any) -> bool | int | float | str | None:
    """An InferParameter's one value (None when none is set)."""
    choice = param.WhichOneof("parameter_choice")
    return None if choice is None else getattr(param, choice)


def _parameters(params: Any) -> dict[str, Any]:
    return {key: parameter_value(p) for key, p in params.items()}


def _typed(tensor: Any) -> list:
    """The typed contents of an input sent without raw bytes ([] for a datatype without them: FP16 is raw only,
    and `decode_input` names an unknown datatype)."""
    field = GRPC_CONTENTS.get(tensor.datatype)
    return [] if field is None else list(getattr(tensor.contents, field))


def _inputs(request: Any, raws: list[memoryview], max_bytes: int, lease: Lease) -> dict[str, np.ndarray]:
    """The inputs, each from its raw contents (one per input not in shared memory), its typed contents or its region."""
    if not request.inputs:
        raise bad_request("inputs: expected a non-empty list")
    arrays: dict[str, np.ndarray] = {}
    used = 0
    for tensor in request.inputs:
        params = _parameters(tensor.parameters)
        raw, data = None, None
        if not v2.in_shm(params) and raws:
            if used >= len(raws):
                raise bad_request(f"raw_input_contents: {len(raws)} entries, but inputs.{tensor.name} needs one too")
            raw, used = raws[used], used + 1
        elif not v2.in_shm(params):
            data = _typed(tensor)
        array = v2.decode_input(tensor.name, tensor.datatype, list(tensor.shape), params, max_bytes, lease, raw, data)
        if tensor.name in arrays:
            raise bad_request(f"inputs.{tensor.name}: given twice")
        arrays[tensor.name] = array
    if used != len(raws):
        raise bad_request(f"raw_input_contents: {len(raws)} entries for {used} inputs that take raw contents")
    return arrays


def from_grpc(
    request: Any, raws: list[memoryview], model: Parameters, max_bytes: int, lease: Lease | None = None
) -> Request:
    """A ModelInferRequest (raw tensors split off) -> the Request the V2 HTTP decoder makes of the same call."""
    lease = lease if lease is not None else Lease(None)  # no registry: a region named is a 400
    arrays = _inputs(request, raws, max_bytes, lease)
    parameters = _parameters(request.parameters)
    _, timeout_s, priority = v2.standard_parameters(parameters)  # binary_data_output: every output is raw here
    model_params = {k: v for k, v in parameters.items() if k not in v2.STANDARD}
    if isinstance(model_params.get("outputs"), str):
        model_params["outputs"] = [o.strip() for o in model_params["outputs"].split(",") if o.strip()]
    requested = [(o.name, _parameters(o.parameters)) for o in request.outputs] or None
    binary, placed = v2.requested_outputs(requested, True, lease)
    params = model.parse_parameters(model_params, list(binary) if requested is not None else None)
    return Request(
        arrays,
        params,
        id=request.id or None,
        timeout_s=timeout_s,
        priority=priority,
        binary_default=True,
        placed=placed,
    )


def _set(param: Any, value: object) -> None:
    if isinstance(value, bool):
        param.bool_param = value
    elif isinstance(value, int):
        param.int64_param = value
    elif isinstance(value, float):
        param.double_param = value
    else:
        param.string_param = str(value)


def to_grpc(
    model: str, request: Request, arrays: dict[str, np.ndarray], timing: dict[str, float], lease: Lease | None = None
) -> bytes:
    """The serialized ModelInferResponse: raw outputs first (in order), outputs placed in shared memory after them,
    each with an empty raw entry, as Triton answers (tritonclient's C++ client reads raw_output_contents[i] for
    every output i)."""
    lease = lease if lease is not None else Lease(None)
    reply = ModelInferResponse(model_name=model, model_version="1", id=request.id or "")
    for key, value in timing.items():
        reply.parameters[key].double_param = value
    raws, placed = [], []
    for name, array in arrays.items():
        arr = v2.little_endian(array)
        entry = {"name": name, "datatype": NUMPY_TO_V2[arr.dtype.name], "shape": list(arr.shape)}
        if name in request.placed:
            placed.append((entry, v2.place(name, arr, request.placed[name], lease)))
        else:
            reply.outputs.add(**entry)
            raws.append(memoryview(arr.reshape(-1)).cast("B"))
    for entry, params in placed:  # after the raw ones: a client pairs raw_output_contents[i] with outputs[i]
        out = reply.outputs.add(**entry)
        for key, value in params.items():
            _set(out.parameters[key], value)
        raws.append(memoryview(b""))
    return join_response(reply.SerializeToString(), raws)
