"""The floor of a graph: FLOPs and bytes per sample, counted from the ONNX graph's own shapes.

FLOPs are 2 per multiply-add of every Conv, Gemm, MatMul and Einsum node, with each node's shapes
read from one real ONNX Runtime run (no symbolic guessing). Element-wise ops, GridSample, pooling,
softmax and norms are not counted: they are memory-bound and small next to the contractions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

COUNTED = ("Conv", "Gemm", "MatMul", "Einsum")


def node_shapes(
    path: str | Path, feeds: dict[str, np.ndarray]
) -> tuple[list[onnx.NodeProto], dict[str, tuple[int, ...]]]:
    """The counted nodes and the runtime shape of every tensor they touch (one unoptimised run)."""
    model = onnx.load(str(path))
    nodes = [n for n in model.graph.node if n.op_type in COUNTED]
    known = {o.name for o in model.graph.output}
    wanted = {name for n in nodes for name in [*n.input, *n.output] if name}
    inits = {i.name: tuple(i.dims) for i in model.graph.initializer}
    extra = sorted(wanted - known - set(inits) - {i.name for i in model.graph.input})
    model.graph.output.extend(onnx.ValueInfoProto(name=name) for name in extra)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(model.SerializeToString(), sess_options=opts, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    values = dict(zip(names, sess.run(names, feeds), strict=True))
    shapes = {k: tuple(v.shape) for k, v in values.items()} | {k: tuple(v.shape) for k, v in feeds.items()} | inits
    return nodes, shapes


def _attr(node: onnx.NodeProto, name: str, default):
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def node_flops(node: onnx.NodeProto, shapes: dict[str, tuple[int, ...]]) -> int:
    """2 x multiply-adds of one contraction node."""
    out = shapes[node.output[0]]
    if node.op_type == "Conv":
        w = shapes[node.input[1]]  # (C_out, C_in / groups, kH, kW)
        return 2 * math.prod(out) * math.prod(w[1:])
    if node.op_type == "Gemm":
        a = shapes[node.input[0]]
        k = a[0] if _attr(node, "transA", 0) else a[1]
        return 2 * math.prod(out) * k
    if node.op_type == "MatMul":
        return 2 * math.prod(out) * shapes[node.input[0]][-1]
    # Einsum: every index letter of the operands runs once per multiply-add
    lhs = _attr(node, "equation", b"").decode().replace(" ", "").split("->")[0].split(",")
    # one term per operand; a term's letters and its operand's dims differ in length only with an ellipsis
    sizes = {c: d for term, name in zip(lhs, node.input, strict=True) for c, d in zip(term, shapes[name], strict=False)}
    return (2 if len(lhs) > 1 else 1) * math.prod(sizes.values())


def graph_floor(path: str | Path, feeds: dict[str, np.ndarray]) -> dict[str, float]:
    """FLOPs, input bytes, output bytes and weight bytes per sample of the graph at the feeds' batch."""
    batch = next(iter(feeds.values())).shape[0]
    nodes, shapes = node_shapes(path, feeds)
    flops = sum(node_flops(n, shapes) for n in nodes)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outputs = sess.run(None, feeds)
    weights = sum(onnx.numpy_helper.to_array(i).nbytes for i in onnx.load(str(path)).graph.initializer)
    return {
        "flops_per_sample": flops / batch,
        "input_bytes_per_sample": sum(v.nbytes for v in feeds.values()) / batch,
        "output_bytes_per_sample": sum(o.nbytes for o in outputs) / batch,
        "weight_bytes": float(weights),
    }
