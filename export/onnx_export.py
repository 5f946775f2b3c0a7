"""Export each graph of a PLAN-S preset to ONNX with the contract's names and dynamic axes."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import onnx
import torch

from model.config import CONTRACT_VERSION
from model.examples import example_inputs
from model.scorer import PlanS

OPSET = 18  # the dynamo exporter writes an invalid model at opset 17
EXPORT_BATCH = 2  # an example batch of 1 can silently fix the batch axis
OUTPUT_NAMES = {
    "style": ("style",),
    "coupler": ("cost_logits", "cost_map", "prior_queries", "waypoints"),
}
SCORER_OUTPUTS = ("cost_logits", "cost_map", "anchor_cost", "fused_scores", "best_anchor")


def output_names(graph: str) -> tuple[str, ...]:
    return OUTPUT_NAMES.get(graph, SCORER_OUTPUTS)


def dynamic_shapes(inputs: dict[str, torch.Tensor | None]) -> dict[str, dict[int, torch.export.Dim] | None]:
    """Batch is dynamic everywhere; the anchor count A and the history length L are dynamic too."""
    batch = torch.export.Dim("batch", min=1, max=4096)
    axes = {"anchors": {1: torch.export.Dim("anchors", min=1, max=8192)}, "history": {1: torch.export.Dim("history_len", min=2, max=256)}}
    axes["scores"] = axes["anchors"]
    return {k: None if v is None else {0: batch} | axes.get(k, {}) for k, v in inputs.items()}


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
    for key, value in {**metadata, "graph": graph}.items():
        proto.metadata_props.add(key=key, value=value)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(proto, str(path))
    return path


def export_preset(model: PlanS, out_dir: str | Path, checkpoint_sha256: str = "") -> dict[str, Path]:
    """Export every graph of `model` to out_dir/<preset>/<graph>.onnx; returns the paths by graph."""
    cfg = model.cfg
    meta = {
        "preset": cfg.name,
        "config": cfg.to_json(),
        "contract_version": CONTRACT_VERSION,
        "checkpoint_sha256": checkpoint_sha256,
        "tool_versions": json.dumps({"torch": torch.__version__, "onnx": onnx.__version__, "opset": OPSET}),
    }
    root = Path(out_dir) / cfg.name
    return {g: export_graph(model, g, root / f"{g}.onnx", meta) for g in model.graph_names}
