"""What the server and each model say about themselves, once for every protocol: V2 HTTP and gRPC metadata, Triton's
model configuration and the v1 model list read these (the gRPC servicer turns the maps into its messages).

The model configuration is Triton's `model_config.proto` in its JSON form (field names as in the proto, enums by
name), built from the same ServingAPI facts as the metadata, so that perf_analyzer and model-analyzer read what the
server does: the batch axis, the queue delay, the priority levels, the instances.
"""

from __future__ import annotations

import json
from importlib.metadata import version
from typing import TYPE_CHECKING, Any

from model.contract import DEFAULT_COST_SOURCE, MODEL_VERSION, OPTIONAL_INPUTS
from service.dtypes import NUMPY_TO_CONFIG
from service.engine import TensorSpec
from service.errors import ApiError
from service.ort_names import CPU
from service.protocol.v2 import tensor_metadata
from service.serving import ServingAPI
from service.settings import Settings

if TYPE_CHECKING:  # service.statistics reads this module, and the runtime reads statistics
    from service.runtime import Runtime

VERSION = version("plans")  # read once: no request touches the package metadata on disk
PLATFORM = "onnxruntime_onnx"
BACKEND = "onnxruntime"
REPLACES_STYLE = "history"  # the style graph turns it into style: a request sends one or the other


def extensions(runtime: Runtime) -> list[str]:
    """The Open Inference Protocol extensions served."""
    served = ["binary_tensor_data", "parameters", "model_configuration", "statistics"]
    return served + (["system_shared_memory"] if runtime.shm is not None else [])


def server(runtime: Runtime) -> dict[str, Any]:
    return {"name": "plans", "version": VERSION, "extensions": extensions(runtime)}


def calibration(api: ServingAPI) -> dict[str, Any]:
    """`{"cost_calibration": ...}` of a preset that fuses rewards (CONTRACT.md), else nothing."""
    return {"cost_calibration": api.calibration} if api.calibration else {}


def model(name: str, api: ServingAPI) -> dict[str, Any]:
    """Every input any cost source takes (lambda is a parameter) and every output; `parameters` names the cost
    sources, the preset's config and its calibration. gRPC's ModelMetadataResponse has no parameters field."""
    return {
        "name": name,
        "versions": [MODEL_VERSION],
        "platform": PLATFORM,
        "inputs": [tensor_metadata(s) for s in api.input_specs().values()],
        "outputs": [tensor_metadata(s) for s in api.output_specs().values()],
        "parameters": {"cost_source": list(api.sources), "config": api.config, **calibration(api)},
    }


def summary(api: ServingAPI) -> dict[str, object]:
    """The v1 model list's entry: cost sources, provider and calibration."""
    return {"cost_sources": list(api.sources), "provider": api.provider, **calibration(api)}


def check_version(model: str, requested: str) -> None:
    """404 for a version other than the one served ("" asks for it)."""
    if requested not in ("", MODEL_VERSION):
        raise ApiError(404, f"version: {model} is served at version {MODEL_VERSION} only, got {requested!r}")


def optional_inputs(api: ServingAPI) -> set[str]:
    """The inputs a request of the default cost source may leave out: the contract's optional ones, history (it
    replaces style), and those only another cost source's graph takes (the rule cost's semantic raster)."""
    default = api.engines[api.sources[DEFAULT_COST_SOURCE]].inputs
    return {n for n in api.input_specs() if n in OPTIONAL_INPUTS or n == REPLACES_STYLE or n not in default}


def _dims(spec: TensorSpec) -> list[int]:
    """The shape without the batch axis (max_batch_size > 0 puts it first), -1 where dynamic."""
    return [-1 if d is None else d for d in spec.shape[1:]]


def _input(spec: TensorSpec, optional: bool) -> dict[str, Any]:
    return {"name": spec.name, "data_type": NUMPY_TO_CONFIG[spec.dtype], "dims": _dims(spec), "optional": optional}


def _output(spec: TensorSpec) -> dict[str, Any]:
    """A per-sample scalar (best_anchor, [B]) is dims [1] reshaped to [], as Triton requires of a batched model."""
    dims = _dims(spec)
    shape = {"dims": dims} if dims else {"dims": [1], "reshape": {"shape": []}}
    return {"name": spec.name, "data_type": NUMPY_TO_CONFIG[spec.dtype], **shape}


def _dynamic_batching(s: Settings) -> dict[str, Any]:
    """The batcher's limits in Triton's terms: it fills a batch up to max_batch_size (no other preferred size),
    waits max_queue_delay for it, orders the queue by priority and sheds or times out past its limits."""
    return {
        "preferred_batch_size": [s.max_batch_size],
        "max_queue_delay_microseconds": round(s.max_queue_delay_ms * 1000),
        "priority_levels": s.priority_levels,
        "default_priority_level": s.default_priority,
        "default_queue_policy": {
            "timeout_action": "REJECT",
            "default_timeout_microseconds": round(s.request_timeout_s * 1e6),
            "allow_timeout_override": True,  # the V2 `timeout` parameter, capped by request_timeout_s
            "max_queue_size": s.queue_limit,
        },
    }


def _instance_group(name: str, api: ServingAPI, s: Settings) -> dict[str, Any]:
    """One instance per worker process (each holds its own sessions), on the provider the sessions run on."""
    kind = "KIND_CPU" if api.provider == CPU else "KIND_GPU"
    return {"name": name, "kind": kind, "count": s.workers, **({"gpus": [0]} if kind == "KIND_GPU" else {})}


def config(name: str, api: ServingAPI) -> dict[str, Any]:
    """Triton's model configuration: the inputs and outputs of `model` (lambda is a parameter, not an input),
    batching, instances, and `parameters` with the cost sources and their `cost_calibration` (JSON text: Triton's
    parameters are strings)."""
    s, optional = api.settings, optional_inputs(api)
    parameters = {"cost_source": ",".join(api.sources), "default_cost_source": DEFAULT_COST_SOURCE}
    if api.calibration:
        parameters["cost_calibration"] = json.dumps(api.calibration, sort_keys=True)
    return {
        "name": name,
        "platform": PLATFORM,
        "backend": BACKEND,
        "version_policy": {"latest": {"num_versions": 1}},
        "max_batch_size": s.max_batch_size,
        "input": [_input(spec, spec.name in optional) for spec in api.input_specs().values()],
        "output": [_output(spec) for spec in api.output_specs().values()],
        "instance_group": [_instance_group(name, api, s)],
        "dynamic_batching": _dynamic_batching(s),
        "parameters": {key: {"string_value": value} for key, value in parameters.items()},
    }
