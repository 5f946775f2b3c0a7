"""plans-export output: contract names and dynamic axes, parity with torch, metadata, fp16 and optimised variants."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper

from export.cli import main
from export.onnx_export import canonical_dims, output_names
from export.variants import FP32_OPS
from export.verify import ParityError, decisive_agreement, parity, relative_error
from model.contract import CONTRACT_VERSION, DIM_RANGES, META_COST_SOURCES, META_DIM_RANGES, SOURCE_GRAPHS
from model.manifest import read_manifest, sha256_file
from model.presets import PlanS
from tests.helpers.checkpoints import SMALL

GRAPHS = [("wote", g) for g in ("style", "learned", "rule", "residual")] + [
    ("resworld", g) for g in ("style", "coupler")
]
VARIANTS = {"fp32": "{g}.onnx", "opt": "{g}.opt.onnx", "fp16": "{g}.fp16.onnx"}


def dims(value: onnx.ValueInfoProto) -> list[str | int]:
    return [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]


@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_graph_names_and_dynamic_axes_follow_the_contract(exported, preset, graph):
    model = exported.model(preset)
    proto = onnx.load(str(exported.preset_dir(preset) / f"{graph}.onnx"))
    module = model.graphs[graph]
    assert sorted(v.name for v in proto.graph.input) == sorted(module.input_names)
    assert [v.name for v in proto.graph.output] == list(output_names(graph))
    for v in [*proto.graph.input, *proto.graph.output]:
        assert dims(v)[0] == "batch", v.name
    shapes = {v.name: dims(v) for v in [*proto.graph.input, *proto.graph.output]}
    for name in ("anchors", "scores", "anchor_cost", "fused_scores"):
        if name in shapes:
            assert shapes[name][1] == "anchors", name
    if "history" in shapes:
        assert shapes["history"] == ["batch", "history_len", 5]
    if "bev" in shapes:
        cfg = model.cfg
        assert shapes["bev"][1:] == [cfg.bev_channels, cfg.grid_h, cfg.grid_w]


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_onnxruntime_matches_torch_at_batch_1_and_4_and_two_anchor_counts(exported, preset, graph, variant):
    report = parity(
        exported.model(preset), graph, exported.preset_dir(preset) / VARIANTS[variant].format(g=graph), variant
    )
    assert report.errors and report.anchors_mismatched == 0
    if graph in ("learned", "rule", "residual"):
        assert report.anchors_compared > 0  # some samples were decisive, so best_anchor was really compared


def test_parity_catches_a_graph_from_other_weights(exported):
    torch.manual_seed(99)
    other = PlanS(SMALL["wote"])
    with pytest.raises(ParityError, match="learned.onnx"):
        parity(other, "learned", exported.preset_dir("wote") / "learned.onnx", "fp32")


def test_relative_error_is_max_abs_error_over_max_abs_reference():
    ref = np.array([[1.0, -4.0], [2.0, 0.5]], dtype=np.float32)
    got = ref + np.array([[0.0, 0.1], [-0.2, 0.0]], dtype=np.float32)
    assert relative_error(ref, got) == pytest.approx(0.2 / 4.0, rel=1e-6)
    assert relative_error(np.zeros(3), np.zeros(3)) == 0.0


def test_best_anchor_compared_only_where_the_top_two_gap_exceeds_the_tolerance():
    fused = np.array([[0.0, 1.0, 0.9999], [0.0, 1.0, 0.5]])  # sample 0: a near tie; sample 1: decisive
    assert decisive_agreement(fused, np.array([1, 1]), np.array([2, 1]), tol=1e-3) == (1, 0)
    assert decisive_agreement(fused, np.array([1, 1]), np.array([1, 2]), tol=1e-3) == (1, 1)


@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_every_file_carries_preset_config_contract_checkpoint_and_tool_metadata(exported, preset, graph):
    digest = sha256_file(exported.checkpoints[preset])
    cfg = exported.model(preset).cfg
    for variant, pattern in VARIANTS.items():
        meta = {
            p.key: p.value for p in onnx.load(str(exported.preset_dir(preset) / pattern.format(g=graph))).metadata_props
        }
        assert meta["preset"] == preset and meta["graph"] == graph and meta["variant"] == variant
        assert json.loads(meta["config"]) == json.loads(cfg.to_json())
        assert meta["contract_version"] == CONTRACT_VERSION
        assert meta["checkpoint_sha256"] == digest
        assert json.loads(meta[META_COST_SOURCES]) == SOURCE_GRAPHS[preset]
        assert json.loads(meta[META_DIM_RANGES]) == {name: list(bounds) for name, bounds in DIM_RANGES.items()}
        versions = json.loads(meta["tool_versions"])
        assert versions["torch"] == torch.__version__ and versions["onnx"] == onnx.__version__
        assert versions["onnxruntime"] == ort.__version__ and versions["opset"] >= 18


@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_fp32_and_fp16_files_pass_the_full_onnx_checker(exported, preset, graph):
    for variant in ("fp32", "fp16"):
        onnx.checker.check_model(str(exported.preset_dir(preset) / VARIANTS[variant].format(g=graph)), full_check=True)


@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_fp16_keeps_wire_dtypes_and_runs_grid_sample_in_fp32(exported, preset, graph):
    d = exported.preset_dir(preset)
    full, half = onnx.load(str(d / f"{graph}.onnx")), onnx.load(str(d / f"{graph}.fp16.onnx"))
    wire = lambda m: [(v.name, v.type.tensor_type.elem_type, dims(v)) for v in [*m.graph.input, *m.graph.output]]  # noqa: E731
    assert wire(half) == wire(full)
    weights = [
        t
        for t in half.graph.initializer
        if t.dims and np.prod(t.dims) > 1 and t.data_type in (TensorProto.FLOAT, TensorProto.FLOAT16)
    ]
    if weights:  # learned graphs: the weights are stored in half precision
        assert any(t.data_type == TensorProto.FLOAT16 for t in weights)
    inferred = onnx.shape_inference.infer_shapes(half)
    types = {v.name: v.type.tensor_type.elem_type for v in [*inferred.graph.value_info, *inferred.graph.input]}
    for node in (n for n in inferred.graph.node if n.op_type in FP32_OPS):
        assert types[node.input[0]] == TensorProto.FLOAT and types[node.input[1]] == TensorProto.FLOAT, node.name


@pytest.mark.parametrize("preset", list(SMALL))
def test_manifest_records_fused_ops_of_the_optimised_graphs(exported, preset):
    manifest = read_manifest(exported.preset_dir(preset))
    for entry in manifest["graphs"].values():
        opt = onnx.load(str(exported.preset_dir(preset) / entry["files"]["opt"]))
        contrib = {n.op_type for n in opt.graph.node if n.domain not in ("", "ai.onnx")}
        assert entry["fused_ops"] == sorted(contrib)  # the exported graphs hold no contrib ops of their own
    assert any(e["fused_ops"] for e in manifest["graphs"].values())


def test_canonical_dims_refuses_a_batch_axis_exported_as_fixed():
    x = helper.make_tensor_value_info("bev", TensorProto.FLOAT, [1, 2])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])
    model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["bev"], ["y"])], "g", [x], [y]))
    with pytest.raises(RuntimeError, match="'bev' axis 0"):
        canonical_dims(model)


def test_cli_without_checkpoints_says_what_to_give(tmp_path):
    with pytest.raises(SystemExit, match="--checkpoint"):
        main(["--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="not found"):
        main(["--checkpoint", str(tmp_path / "none.safetensors"), "--out", str(tmp_path)])


@pytest.mark.slow
@pytest.mark.parametrize("preset", list(SMALL))
def test_full_contract_shapes_export_and_match_torch(tmp_path, preset):
    from export.cli import export_checkpoint
    from model.checkpoint import save_checkpoint
    from model.config import PRESETS

    ckpt = save_checkpoint(PlanS(PRESETS[preset]()), tmp_path / f"{preset}.safetensors")
    manifest = export_checkpoint(ckpt, tmp_path / "onnx", fp16=True)  # raises ParityError on a mismatch
    for graph, entry in manifest["graphs"].items():
        assert max(entry["parity"]["fp32"]["rel_error"].values()) <= 1e-4, graph
        assert max(entry["parity"]["fp16"]["rel_error"].values()) <= 1e-2, graph
