"""FLOP and byte counts of a graph against hand counts and torch's own FlopCounterMode."""

from __future__ import annotations

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper
from torch.utils.flop_counter import FlopCounterMode

from bench import graphs
from bench.floor import graph_floor


def handmade_graph(path) -> None:
    """Conv (groups 2, stride 2) -> flatten -> Gemm (transA) ; MatMul (batched) ; Einsum (two operands)."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((6, 2, 3, 3)).astype(np.float32), "w")  # C_out 6, C_in/groups 2
    g = numpy_helper.from_array(rng.standard_normal((5, 7)).astype(np.float32), "g")  # A^T: (K=5, M=7)
    h = numpy_helper.from_array(rng.standard_normal((5, 3)).astype(np.float32), "h")
    m = numpy_helper.from_array(rng.standard_normal((4, 9)).astype(np.float32), "m")
    e = numpy_helper.from_array(rng.standard_normal((9, 2)).astype(np.float32), "e")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["y"], group=2, strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("Gemm", ["g", "h"], ["z"], transA=1),
        helper.make_node("MatMul", ["a", "m"], ["b"]),
        helper.make_node("Einsum", ["b", "e"], ["c"], equation="bij,jk->bik"),
    ]
    graph = helper.make_graph(
        nodes,
        "handmade",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8]),
            helper.make_tensor_value_info("a", TensorProto.FLOAT, [1, 3, 4]),
        ],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in ("y", "z", "c")],
        [w, g, h, m, e],
    )
    onnx.save_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))


def test_flops_of_each_contraction_match_a_hand_count(tmp_path):
    handmade_graph(tmp_path / "g.onnx")
    feeds = {"x": np.ones((1, 4, 8, 8), np.float32), "a": np.ones((1, 3, 4), np.float32)}
    conv = 2 * (6 * 4 * 4) * (2 * 3 * 3)  # output 6x4x4, each a 2x3x3 dot product
    gemm = 2 * 7 * 3 * 5  # (7 x 5) @ (5 x 3)
    matmul = 2 * 3 * 9 * 4  # (3 x 4) @ (4 x 9)
    einsum = 2 * 1 * 3 * 9 * 2  # letters b, i, j, k
    f = graph_floor(tmp_path / "g.onnx", feeds)
    assert f["flops_per_sample"] == conv + gemm + matmul + einsum
    assert f["input_bytes_per_sample"] == 4 * (4 * 8 * 8 + 3 * 4)
    assert f["output_bytes_per_sample"] == 4 * (6 * 4 * 4 + 7 * 3 + 3 * 2)
    assert f["weight_bytes"] == 4 * (6 * 2 * 9 + 5 * 7 + 5 * 3 + 4 * 9 + 9 * 2)


def test_wote_flops_match_torch_flop_counter(tiny_wote):
    batch = 3
    f = graph_floor(tiny_wote.onnx_path, graphs.feeds(tiny_wote, batch))
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        tiny_wote.model.graphs[tiny_wote.graph](**graphs.torch_inputs(tiny_wote, batch))
    assert f["flops_per_sample"] == counter.get_total_flops() / batch
    cfg = tiny_wote.cfg
    assert f["input_bytes_per_sample"] >= 4 * cfg.bev_channels * cfg.grid_h * cfg.grid_w  # the BEV dominates
