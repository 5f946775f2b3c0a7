"""The one decoded inference request, whatever protocol it came by: arrays, parsed parameters, how to answer."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from model.contract import DEFAULT_COST_SOURCE, DEFAULT_LAMBDA, DEFAULT_OUTPUT_DTYPE
from service.shm_region import count


@dataclass(frozen=True)
class Params:
    """The model's request parameters, validated against the served model (`ServingAPI.parse_parameters`)."""

    cost_source: str = DEFAULT_COST_SOURCE
    lam: float = DEFAULT_LAMBDA
    outputs: tuple[str, ...] = ()
    output_dtype: str = DEFAULT_OUTPUT_DTYPE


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


@dataclass(frozen=True)
class Request:
    """One inference request: its input arrays (views of the body or of shared memory) and parsed parameters, the
    request's own deadline and priority, and how its answer is encoded (`v1` media and tensor format; V2 and gRPC:
    which outputs travel as binary and which are written into shared memory)."""

    arrays: dict[str, np.ndarray]
    params: Params
    id: object = None  # V2's `id` as given (echoed in the answer), gRPC's when not empty
    timeout_s: float | None = None  # the request's own deadline, capped by request_timeout_s; None: the server's
    priority: int = 0  # Triton's meaning: 1 is the highest; 0 is the default level
    media_type: str = ""  # v1: the answer's media type (msgpack or JSON)
    tensor_format: str = ""  # v1 JSON answers: base64 tensors or nested lists
    binary: dict[str, bool] = field(default_factory=dict)  # V2: output -> travels as a binary tail
    binary_default: bool = False  # V2: for outputs not named in `binary`
    placed: dict[str, ShmRange] = field(default_factory=dict)  # V2 and gRPC: outputs written into shared memory


class Parameters(Protocol):
    """What a decoder needs of the served model: its parameter check (`ServingAPI.parse_parameters`)."""

    def parse_parameters(self, parameters: object, outputs: list[str] | None = None) -> Params: ...
