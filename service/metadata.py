"""What the server and each model say about themselves, once for every protocol: V2 HTTP and gRPC metadata and the
v1 model list read these (the gRPC servicer turns the maps into its messages)."""

from __future__ import annotations

from importlib.metadata import version
from typing import Any

from service.protocol.v2 import tensor_metadata
from service.runtime import Runtime
from service.serving import ServingAPI

VERSION = version("plans")  # read once: no request touches the package metadata on disk
PLATFORM = "onnxruntime_onnx"


def extensions(runtime: Runtime) -> list[str]:
    """The Open Inference Protocol extensions served."""
    return ["binary_tensor_data", "parameters"] + (["system_shared_memory"] if runtime.shm is not None else [])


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
        "versions": ["1"],
        "platform": PLATFORM,
        "inputs": [tensor_metadata(s) for s in api.input_specs().values()],
        "outputs": [tensor_metadata(s) for s in api.output_specs().values()],
        "parameters": {"cost_source": list(api.sources), "config": api.config, **calibration(api)},
    }


def summary(api: ServingAPI) -> dict[str, object]:
    """The v1 model list's entry: cost sources, provider and calibration."""
    return {"cost_sources": list(api.sources), "provider": api.provider, **calibration(api)}
