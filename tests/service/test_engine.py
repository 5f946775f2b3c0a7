"""The ONNX Runtime engine on a hand-built graph: signature, metadata, numpy reference, IO binding,
the provider it really runs on, and clear errors for bad model files."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

import service
from model.contract import DIM_RANGES
from service.engine import CPU, CUDA, PROBE_GRAPH, TENSORRT, Engine, ModelLoadError, select_providers
from service.serving import dim_limits
from service.settings import Settings

CONFIG = {"preset": "wote", "num_anchors": 5}


def tiny_scorer(path: Path) -> Path:
    """cost_map = sigmoid(bev); fused_scores = scores + lam * sum_t,xy anchors; best_anchor = argmax.

    Dynamic batch and anchors.
    """
    f = TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("bev", f, ["batch", 2, 3, 3]),
        helper.make_tensor_value_info("anchors", f, ["batch", "anchors", 4, 2]),
        helper.make_tensor_value_info("scores", f, ["batch", "anchors"]),
        helper.make_tensor_value_info("lam", f, ["batch"]),
    ]
    outputs = [
        helper.make_tensor_value_info("cost_map", f, ["batch", 2, 3, 3]),
        helper.make_tensor_value_info("fused_scores", f, ["batch", "anchors"]),
        helper.make_tensor_value_info("best_anchor", TensorProto.INT64, ["batch"]),
    ]
    axes = helper.make_tensor("axes", TensorProto.INT64, [2], [2, 3])
    one = helper.make_tensor("one", TensorProto.INT64, [1], [1])
    nodes = [
        helper.make_node("Sigmoid", ["bev"], ["cost_map"]),
        helper.make_node("ReduceSum", ["anchors", "axes"], ["total"], keepdims=0),  # (B, A)
        helper.make_node("Unsqueeze", ["lam", "one"], ["lam1"]),  # (B, 1)
        helper.make_node("Mul", ["total", "lam1"], ["scaled"]),
        helper.make_node("Add", ["scores", "scaled"], ["fused_scores"]),
        helper.make_node("ArgMax", ["fused_scores"], ["best_anchor"], axis=1, keepdims=0),
    ]
    model = helper.make_model(
        helper.make_graph(nodes, "tiny", inputs, outputs, [axes, one]), opset_imports=[helper.make_opsetid("", 18)]
    )
    for key, value in {"preset": "wote", "graph": "learned", "variant": "fp32", "config": json.dumps(CONFIG)}.items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model, full_check=True)
    onnx.save_model(model, str(path))
    return path


def reference(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The same computation in float64 numpy."""
    fused = feeds["scores"] + feeds["lam"][:, None] * feeds["anchors"].astype(np.float64).sum(axis=(2, 3))
    return {
        "cost_map": 1.0 / (1.0 + np.exp(-feeds["bev"].astype(np.float64))),
        "fused_scores": fused,
        "best_anchor": fused.argmax(axis=1),
    }


def random_feeds(batch: int, anchors: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "bev": rng.normal(size=(batch, 2, 3, 3)).astype(np.float32),
        "anchors": rng.normal(size=(batch, anchors, 4, 2)).astype(np.float32),
        "scores": rng.normal(size=(batch, anchors)).astype(np.float32),
        "lam": rng.uniform(0, 2, size=batch).astype(np.float32),
    }


def assert_matches_reference(out: dict[str, np.ndarray], feeds: dict[str, np.ndarray]) -> None:
    ref = reference(feeds)
    np.testing.assert_allclose(out["cost_map"], ref["cost_map"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out["fused_scores"], ref["fused_scores"], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out["best_anchor"], ref["best_anchor"])


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return tiny_scorer(tmp_path_factory.mktemp("engine") / "learned.onnx")


def test_signature_and_metadata_come_from_the_file(model_path):
    engine = Engine(model_path)
    assert list(engine.inputs) == ["bev", "anchors", "scores", "lam"]
    assert engine.inputs["anchors"].shape == (None, None, 4, 2) and engine.inputs["anchors"].dim_names[:2] == (
        "batch",
        "anchors",
    )
    assert engine.outputs["best_anchor"].dtype == "int64"
    assert (engine.preset, engine.graph, engine.config) == ("wote", "learned", CONFIG)
    assert engine.example_feeds(batch=3)["scores"].shape == (3, CONFIG["num_anchors"])


@pytest.mark.parametrize("batch,anchors", [(1, 5), (4, 9)])
def test_run_matches_a_numpy_reference_at_any_batch_and_anchor_count(model_path, batch, anchors):
    feeds = random_feeds(batch, anchors, seed=batch)
    assert_matches_reference(Engine(model_path, warmup=False).run(feeds), feeds)


def test_run_returns_only_the_outputs_asked_for(model_path):
    out = Engine(model_path).run(random_feeds(2, 5, seed=0), outputs=["best_anchor"])
    assert list(out) == ["best_anchor"]


def test_providers_the_build_lacks_are_skipped_in_order():
    available = ort.get_available_providers()
    assert select_providers(["NoSuchExecutionProvider", CPU]) == [CPU]
    assert select_providers(["NoSuchExecutionProvider"]) == [CPU]
    runs = [
        p
        for p in (TENSORRT, CUDA, CPU)
        if p in available and p in ort.InferenceSession(PROBE_GRAPH, providers=[p]).get_providers()
    ]  # ORT's own answer
    assert select_providers([TENSORRT, CUDA, CPU]) == runs


def test_threads_setting_reaches_the_session(model_path):
    engine = Engine(model_path, threads=1, optimization="extended")
    opts = engine.session.get_session_options()
    assert opts.intra_op_num_threads == 1
    assert opts.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED


def test_missing_truncated_and_non_onnx_files_raise_naming_the_file(model_path, tmp_path):
    with pytest.raises(ModelLoadError, match=r"absent\.onnx: model file not found"):
        Engine(tmp_path / "absent.onnx")
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(model_path.read_bytes()[: model_path.stat().st_size // 2])
    with pytest.raises(ModelLoadError, match=r"truncated\.onnx: not a loadable ONNX model"):
        Engine(truncated)
    other = tmp_path / "weights.onnx"
    other.write_text('{"this": "is JSON, not ONNX"}')
    with pytest.raises(ModelLoadError, match=r"weights\.onnx: not a loadable ONNX model"):
        Engine(other)


def with_metadata(path: Path, **props: str) -> Path:
    model = onnx.load(str(path))
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save_model(model, str(path))
    return path


def test_input_limits_come_from_the_graph_metadata_else_the_contract_tightened_by_settings(tmp_path):
    plain = Engine(tiny_scorer(tmp_path / "plain.onnx"))  # no dim_ranges metadata: the contract's defaults
    low, high = DIM_RANGES["anchors"]
    both = {1: (low, high, "anchors")}
    assert dim_limits({"learned": plain}, Settings()) == {"anchors": both, "scores": both}
    narrow = Engine(with_metadata(tiny_scorer(tmp_path / "narrow.onnx"), dim_ranges=json.dumps({"anchors": [3, 7]})))
    assert dim_limits({"learned": narrow}, Settings())["anchors"] == {1: (3, 7, "anchors")}
    assert dim_limits({"learned": narrow}, Settings(max_anchors=5))["scores"] == {1: (3, 5, "anchors")}
    assert dim_limits({"learned": narrow}, Settings(max_anchors=50))["scores"] == {1: (3, 7, "anchors")}
    assert dim_limits({"a": plain, "b": narrow}, Settings())["anchors"] == {1: (3, 7, "anchors")}  # the tightest


def blocked_import(blocked: tuple[str, ...], modules: str) -> subprocess.CompletedProcess:
    code = f"import sys; sys.modules.update(dict.fromkeys({blocked!r})); import {modules}"  # None: import fails
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)


def test_settings_parse_without_onnxruntime_and_the_service_loads_without_torch():
    for blocked, modules in [(("onnxruntime",), "service.settings"), (("torch",), "service.app, service.cli")]:
        done = blocked_import(blocked, modules)
        assert done.returncode == 0, done.stderr
    assert blocked_import(("torch",), "export.onnx_export").returncode != 0  # the check itself can fail


def test_no_service_module_imports_the_export_package():
    root = Path(service.__file__).parent
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not [n for n in names if n.split(".")[0] == "export"], f"{path} imports {names}"
