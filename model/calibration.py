"""The calibration of each wote cost source: the anchor cost the scorer fuses is `scale * c + offset`, and
`default_lambda` is the fusion weight served when a request names none. Fitted by model.eval.calibrate
(scale and offset on training scenes, lambda on validation scenes), stored in the checkpoint's metadata,
held by the scorer graphs as buffers (so the exported graphs compute with it) and written into the exported
graphs' metadata (so the service reads its default lambda there). Identity and lambda = 1 until fitted."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Protocol

from torch import nn

from model.contract import DEFAULT_LAMBDA
from model.graphs import AnchorScorer


class PlanS(Protocol):
    """What calibration reads of a model (model.presets.PlanS): its graphs. A protocol, not an import: the
    presets import this module."""

    graphs: nn.ModuleDict


@dataclass(frozen=True)
class SourceCalibration:
    """One cost source's calibration."""

    scale: float = 1.0  # > 0: the penalty still grows with the cost
    offset: float = 0.0
    default_lambda: float = DEFAULT_LAMBDA

    def __post_init__(self) -> None:
        if not self.scale > 0.0 or not self.default_lambda >= 0.0:
            raise ValueError(f"calibration needs scale > 0 and default_lambda >= 0, got {self}")


Calibration = dict[str, SourceCalibration]  # by cost source


def scorers(model: PlanS) -> dict[str, AnchorScorer]:
    """The model's anchor-scoring graphs by cost source (none for a preset without reward fusion)."""
    return {name: g for name, g in model.graphs.items() if isinstance(g, AnchorScorer)}


def get_calibration(model: PlanS) -> Calibration:
    return {
        name: SourceCalibration(float(g.cost_scale), float(g.cost_offset), g.default_lambda)
        for name, g in scorers(model).items()
    }


def set_calibration(model: PlanS, calibration: Calibration) -> None:
    """Write each source's calibration into its scorer; a source the model has no scorer for is an error."""
    graphs = scorers(model)
    unknown = sorted(set(calibration) - set(graphs))
    if unknown:
        raise ValueError(f"calibration for {unknown}, but the model scores anchors only for {sorted(graphs)}")
    for name, cal in calibration.items():
        g = graphs[name]
        g.cost_scale.fill_(cal.scale)
        g.cost_offset.fill_(cal.offset)
        g.default_lambda = cal.default_lambda


def to_json(calibration: Calibration) -> str:
    return json.dumps({k: dataclasses.asdict(v) for k, v in calibration.items()}, sort_keys=True)


def from_json(text: str) -> Calibration:
    return {k: SourceCalibration(**v) for k, v in json.loads(text).items()}


def identity(model: PlanS) -> Calibration:
    """The uncalibrated state (scale 1, offset 0, lambda 1) of every scorer of the model."""
    return {name: SourceCalibration() for name in scorers(model)}
