"""Export each graph of a PLAN-S preset to ONNX with the contract's names and dynamic axes."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import onnxruntime
import torch

from model.calibration import get_calibration, to_json
from model.contract import (
    BATCH_DIM,
    CONTRACT_VERSION,
    COUPLER_GRAPH,
    COUPLER_OUTPUTS,
    DIM_RANGES,
    DYNAMIC_AXES,
    META_CALIBRATION,
    META_COST_SOURCES,
    META_DIM_RANGES,
    SCORER_OUTPUTS,
    SOURCE_GRAPHS,
    STYLE_GRAPH,
    STYLE_OUTPUTS,
    dim_ranges_from_meta,
    dim_ranges_to_meta,
)
from model.examples import example_inputs
from model.manifest import sha256_file
from model.presets import PlanS

__all__ = ["OPSET", "export_graph", "export_preset", "output_names", "preset_metadata", "sha256_file"]

OPSET = 18  # the dynamo exporter writes an invalid model at opset 17
EXPORT_BATCH = 2  # an example batch of 1 can silently fix the batch axis
OUTPUT_NAMES = {STYLE_GRAPH: STYLE_OUTPUTS, COUPLER_GRAPH: COUPLER_OUTPUTS}  # any other graph is a scorer


def output_names(graph: str) -> tuple[str, ...]:
    return OUTPUT_NAMES.get(graph, SCORER_OUTPUTS)


def axis_names(name: str) -> dict[int, str]:
    """Symbolic dim names of one input's dynamic axes, batch first."""
    return {0: BATCH_DIM} | DYNAMIC_AXES.get(name, {})


def dynamic_shapes(
    inputs: dict[str, torch.Tensor | None],
    ranges: dict[str, tuple[int, int]] = DIM_RANGES,
) -> dict[str, dict[int, torch.export.Dim] | None]:
    """torch.export Dims for every present input: one shared Dim object per symbolic name."""
    dims = {n: torch.export.Dim(n, min=lo, max=hi) for n, (lo, hi) in ranges.items()}
    return {k: None if v is None else {a: dims[n] for a, n in axis_names(k).items()} for k, v in inputs.items()}


def _shapes(graph: onnx.GraphProto):
    """Every typed tensor shape in the graph (inputs, outputs, intermediate value infos)."""
    for v in [*graph.input, *graph.output, *graph.value_info]:
        if v.type.HasField("tensor_type"):
            yield v.name, v.type.tensor_type.shape


def canonical_dims(proto: onnx.ModelProto) -> None:
    """Rename the exporter's symbolic dims (s20, s51, ...) to the contract's: batch, anchors, history_len, ...

    Raises when an axis that must be dynamic came out fixed (the batch-of-1 pitfall).
    """
    rename: dict[str, str] = {}
    for v in proto.graph.input:
        dims = v.type.tensor_type.shape.dim
        for axis, name in axis_names(v.name).items():
            if not dims[axis].dim_param:
                raise RuntimeError(
                    f"input {v.name!r} axis {axis} ({name}) was exported as fixed size {dims[axis].dim_value}"
                )
            rename[dims[axis].dim_param] = name
    for _, shape in _shapes(proto.graph):
        for d in shape.dim:
            if d.dim_param in rename:
                d.dim_param = rename[d.dim_param]


def tool_versions() -> dict[str, str | int]:
    return {
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
        "opset": OPSET,
    }


def preset_metadata(
    model: PlanS,
    checkpoint_sha256: str = "",
    dim_ranges: dict[str, tuple[int, int]] = DIM_RANGES,
) -> dict[str, str]:
    """The metadata props every exported file of this preset carries: the service reads its limits and (wote) its
    default lambda per cost source from them; the calibration itself is computed inside the scorer graphs."""
    return {
        "preset": model.cfg.name,
        "config": model.cfg.to_json(),
        "contract_version": CONTRACT_VERSION,
        META_COST_SOURCES: json.dumps(SOURCE_GRAPHS[model.cfg.name], sort_keys=True),
        META_DIM_RANGES: dim_ranges_to_meta(dim_ranges),
        META_CALIBRATION: to_json(get_calibration(model)),
        "checkpoint_sha256": checkpoint_sha256,
        "tool_versions": json.dumps(tool_versions(), sort_keys=True),
    }


def set_metadata(proto: onnx.ModelProto, metadata: dict[str, str]) -> None:
    """Replace or add metadata props by key."""
    kept = [p for p in proto.metadata_props if p.key not in metadata]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=value)


def export_graph(model: PlanS, graph: str, path: Path, metadata: dict[str, str]) -> Path:
    """Write one graph as a self-contained .onnx file carrying `metadata` as its metadata props.

    The dynamic ranges are those the metadata records (the contract's defaults where it records none), so the
    file says what it was exported with.
    """
    module = model.graphs[graph].eval()
    inputs = example_inputs(model.cfg, graph, batch=EXPORT_BATCH)
    shapes = dynamic_shapes(inputs, dim_ranges_from_meta(metadata))
    with torch.no_grad():
        program = torch.onnx.export(
            module,
            (),
            kwargs=inputs,
            dynamic_shapes=shapes,
            opset_version=OPSET,
            output_names=list(output_names(graph)),
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    proto = program.model_proto
    canonical_dims(proto)
    set_metadata(proto, {**metadata, "graph": graph, "variant": "fp32"})
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(proto, str(path))
    return path


def export_preset(
    model: PlanS,
    out_dir: str | Path,
    checkpoint_sha256: str = "",
    dim_ranges: dict[str, tuple[int, int]] = DIM_RANGES,
) -> dict[str, Path]:
    """Export every graph of `model` to out_dir/<preset>/<graph>.onnx; returns the paths by graph."""
    meta = preset_metadata(model, checkpoint_sha256, dim_ranges)
    root = Path(out_dir) / model.cfg.name
    return {g: export_graph(model, g, root / f"{g}.onnx", meta) for g in model.graph_names}
