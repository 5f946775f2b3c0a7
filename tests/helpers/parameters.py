"""A stand-in for the served model's parameter check, for decoder tests that look at tensors only: it records what
the decoder hands over and parses nothing (service.serving.ServingAPI.parse_parameters is tested on its own)."""

from __future__ import annotations

from service.protocol.request import Params


class Recorded:
    """`parse_parameters` that keeps its arguments: the model parameters and the requested outputs."""

    def __init__(self) -> None:
        self.parameters: object = None
        self.outputs: list[str] | None = None

    def parse_parameters(self, parameters: object, outputs: list[str] | None = None) -> Params:
        self.parameters, self.outputs = parameters, outputs
        return Params(outputs=tuple(outputs or ()))
