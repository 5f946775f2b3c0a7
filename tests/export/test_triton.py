"""The Triton model repository: every config.pbtxt parses into Triton's own ModelConfig and matches its ONNX graph."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import onnx
import pytest
import tritonclient
from google.protobuf import text_format

from export.triton import model_name

GRAPHS = [("wote", g) for g in ("style", "learned", "rule", "residual")] + [
    ("resworld", g) for g in ("style", "coupler")
]
TYPES = {
    onnx.TensorProto.FLOAT: "TYPE_FP32",
    onnx.TensorProto.UINT8: "TYPE_UINT8",
    onnx.TensorProto.INT64: "TYPE_INT64",
}


def model_config_pb2():
    """Triton's generated model_config_pb2 from tritonclient, loaded by file: tritonclient.grpc's package
    __init__ needs grpcio, whose tritonclient extra would pin protobuf below this project's version."""
    path = Path(tritonclient.__file__).parent / "grpc" / "model_config_pb2.py"
    spec = importlib.util.spec_from_file_location("triton_model_config_pb2", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PB2 = model_config_pb2()


def parse(path: Path):
    return text_format.Parse(path.read_text(), PB2.ModelConfig())


def check_tensor(entry, value: onnx.ValueInfoProto) -> None:
    """Triton dims are the ONNX dims without the batch axis, -1 where dynamic; a (B,) tensor is [1] reshaped to []."""
    t = value.type.tensor_type
    expected = [d.dim_value if d.HasField("dim_value") else -1 for d in t.shape.dim[1:]]
    assert entry.name == value.name
    assert PB2.DataType.Name(entry.data_type) == TYPES[t.elem_type]
    if expected:
        assert list(entry.dims) == expected and not entry.HasField("reshape")
    else:
        assert list(entry.dims) == [1] and list(entry.reshape.shape) == []


@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_config_parses_into_triton_model_config_and_matches_the_graph(exported, preset, graph):
    model_dir = exported.triton / model_name(preset, graph)
    config = parse(model_dir / "config.pbtxt")
    proto = onnx.load(str(model_dir / "1" / "model.onnx"))
    assert config.name == model_dir.name and config.platform == "onnxruntime_onnx"
    assert config.max_batch_size > 0
    assert all(v.type.tensor_type.shape.dim[0].dim_param == "batch" for v in [*proto.graph.input, *proto.graph.output])
    assert len(config.input) == len(proto.graph.input) and len(config.output) == len(proto.graph.output)
    for entry, value in zip(config.input, proto.graph.input, strict=True):
        check_tensor(entry, value)
    for entry, value in zip(config.output, proto.graph.output, strict=True):
        check_tensor(entry, value)
    assert (
        config.HasField("dynamic_batching")
        and max(config.dynamic_batching.preferred_batch_size) <= config.max_batch_size
    )
    assert [PB2.ModelInstanceGroup.Kind.Name(g.kind) for g in config.instance_group] == ["KIND_GPU"]
    (trt,) = config.optimization.execution_accelerators.gpu_execution_accelerator
    assert trt.name == "tensorrt" and trt.parameters["precision_mode"] == "FP16"


@pytest.mark.parametrize("preset,graph", GRAPHS)
def test_repository_model_is_the_exported_fp32_graph(exported, preset, graph):
    copied = exported.triton / model_name(preset, graph) / "1" / "model.onnx"
    assert copied.read_bytes() == (exported.preset_dir(preset) / f"{graph}.onnx").read_bytes()
