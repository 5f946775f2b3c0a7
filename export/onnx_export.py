"""Export each graph of a PLAN-S preset to ONNX with the contract's names and dynamic axes."""
from __future__ import annotations

import json
from pathlib import Path

import onnx
import onnxruntime
import torch

from export.manifest import sha256_file
from model.config import CONTRACT_VERSION
from model.examples import example_inputs
from model.scorer import PlanS

__all__ = ["OPSET", "export_graph", "export_preset", "output_names", "preset_metadata", "sha256_file"]

OPSET = 18  # the dynamo exporter writes an invalid model at opset 17
EXPORT_BATCH = 2  # an example batch of 1 can silently fix the batch axis
OUTPUT_NAMES = {
    "style": ("style",),
    "coupler": ("cost_logits", "cost_map", "prior_queries", "waypoints"),
}
SCORER_OUTPUTS = ("cost_logits", "cost_map", "anchor_cost", "fused_scores", "best_anchor")
# dynamic axes besides the batch (axis 0 of every input): input name -> {axis: symbolic dim name}
DYNAMIC_AXES = {
    "anchors": {1: "anchors"},
    "scores": {1: "anchors"},
    "history": {1: "history_len"},
    "semantic": {1: "semantic_h", 2: "semantic_w"},
}
DIM_RANGES = {"batch": (1, 4096), "anchors": (1, 8192), "history_len": (2, 256), "semantic_h": (2, 4096), "semantic_w": (2, 4096)}


def output_names(graph: str) -> tuple[str, ...]:
    return OUTPUT_NAMES.get(graph, SCORER_OUTPUTS)


def axis_names(name: str) -> dict[int, str]:
    """Symbolic dim names of one input's dynamic axes, batch first."""
    return {0: "batch"} | DYNAMIC_AXES.get(name, {})


def dynamic_shapes(inputs: dict[str, torch.Tensor | None]) -> dict[str, dict[int, torch.export.Dim] | None]:
    """torch.export Dims for every present input: one shared Dim object per symbolic name."""
    dims = {n: torch.export.Dim(n, min=lo, max=hi) for n, (lo, hi) in DIM_RANGES.items()}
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
                raise RuntimeError(f"input {v.name!r} axis {axis} ({name}) was exported as fixed size {dims[axis].dim_value}")
            rename[dims[axis].dim_param] = name
    for _, shape in _shapes(proto.graph):
        for d in shape.dim:
            if d.dim_param in rename:
                d.dim_param = rename[d.dim_param]


def tool_versions() -> dict[str, str | int]:
    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__, "opset": OPSET}


def preset_metadata(model: PlanS, checkpoint_sha256: str = "") -> dict[str, str]:
    """The metadata props every exported file of this preset carries."""
    return {
        "preset": model.cfg.name,
        "config": model.cfg.to_json(),
        "contract_version": CONTRACT_VERSION,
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
    """Write one graph as a self-contained .onnx file carrying `metadata` as its metadata props."""
    module = model.graphs[graph].eval()
    inputs = example_inputs(model.cfg, graph, batch=EXPORT_BATCH)
    with torch.no_grad():
        program = torch.onnx.export(
            module, (), kwargs=inputs, dynamic_shapes=dynamic_shapes(inputs), opset_version=OPSET,
            output_names=list(output_names(graph)), dynamo=True, external_data=False, verbose=False,
        )
    proto = program.model_proto
    canonical_dims(proto)
    set_metadata(proto, {**metadata, "graph": graph, "variant": "fp32"})
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(proto, str(path))
    return path


def export_preset(model: PlanS, out_dir: str | Path, checkpoint_sha256: str = "") -> dict[str, Path]:
    """Export every graph of `model` to out_dir/<preset>/<graph>.onnx; returns the paths by graph."""
    meta = preset_metadata(model, checkpoint_sha256)
    root = Path(out_dir) / model.cfg.name
    return {g: export_graph(model, g, root / f"{g}.onnx", meta) for g in model.graph_names}
