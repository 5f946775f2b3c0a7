"""Derived graphs of an exported fp32 file: the fp16 variant and the ONNX Runtime-optimised one."""

from __future__ import annotations

from pathlib import Path

import onnx
import onnxruntime as ort
from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16
from onnxruntime.transformers.onnx_model import OnnxModel

# Ops kept in fp32 beyond onnxruntime's defaults: ORT's CUDA GridSample kernel exists for float only, so an
# fp16 GridSample would be placed on the CPU. (The converter rounds a blocked node's inputs and outputs to fp16,
# so blocking keeps only the op's own arithmetic in fp32, not the values around it.)
FP32_OPS = ("GridSample",)
STANDARD_DOMAINS = ("", "ai.onnx")


def to_fp16(src: Path, dst: Path) -> Path:
    """fp16 weights and arithmetic inside, fp32/uint8/int64 on the wire (keep_io_types); metadata kept."""
    model = onnx.load(str(src))
    half = convert_float_to_float16(model, keep_io_types=True, op_block_list=[*DEFAULT_OP_BLOCK_LIST, *FP32_OPS])
    wrapped = OnnxModel(half)
    wrapped.topological_sort()  # the converter appends its input casts after their consumers
    half = wrapped.model
    for p in half.metadata_props:
        if p.key == "variant":
            p.value = "fp16"
    onnx.save_model(half, str(dst))
    return dst


def optimize(src: Path, dst: Path) -> Path:
    """Save the graph as ONNX Runtime rewrites it at ORT_ENABLE_EXTENDED on CPU (ALL bakes in this CPU's layouts)."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    opts.optimized_model_filepath = str(dst)
    ort.InferenceSession(str(src), sess_options=opts, providers=["CPUExecutionProvider"])
    model = onnx.load(str(dst))
    for p in model.metadata_props:
        if p.key == "variant":
            p.value = "opt"
    onnx.save_model(model, str(dst))
    return dst


def fused_ops(original: Path, optimized: Path) -> list[str]:
    """Fused kernels ONNX Runtime introduced: contrib-domain op types in the optimised graph, not in the original."""

    def contrib(path: Path) -> set[str]:
        return {n.op_type for n in onnx.load(str(path)).graph.node if n.domain not in STANDARD_DOMAINS}

    return sorted(contrib(optimized) - contrib(original))
