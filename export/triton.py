"""An NVIDIA Triton Inference Server model repository for the exported graphs (onnxruntime backend)."""

from __future__ import annotations

import shutil
from pathlib import Path

import onnx

MAX_BATCH_SIZE = 64
PREFERRED_BATCH_SIZES = (4, 8, 16)
MAX_QUEUE_DELAY_US = 2000
TRITON_DTYPES = {
    onnx.TensorProto.FLOAT: "TYPE_FP32",
    onnx.TensorProto.FLOAT16: "TYPE_FP16",
    onnx.TensorProto.UINT8: "TYPE_UINT8",
    onnx.TensorProto.INT64: "TYPE_INT64",
}


def model_name(preset: str, graph: str) -> str:
    return f"{preset}_{graph}"


def tensor_block(value: onnx.ValueInfoProto) -> str:
    """One input/output entry: dims without the batch axis, -1 for dynamic; a (B,) tensor is dims [1] reshaped to []."""
    t = value.type.tensor_type
    dims = [d.dim_value if d.HasField("dim_value") else -1 for d in t.shape.dim[1:]]
    lines = [
        f'    name: "{value.name}"',
        f"    data_type: {TRITON_DTYPES[t.elem_type]}",
        f"    dims: [ {', '.join(map(str, dims or [1]))} ]",
    ]
    if not dims:
        lines.append("    reshape: { shape: [ ] }")
    return "  {\n" + "\n".join(lines) + "\n  }"


def config_pbtxt(model: onnx.ModelProto, name: str, max_batch_size: int = MAX_BATCH_SIZE) -> str:
    """The config.pbtxt text of one graph: ONNX Runtime on the GPU, dynamic batching, TensorRT FP16 as accelerator."""
    inputs = ",\n".join(tensor_block(v) for v in model.graph.input)
    outputs = ",\n".join(tensor_block(v) for v in model.graph.output)
    return f"""name: "{name}"
platform: "onnxruntime_onnx"
max_batch_size: {max_batch_size}
input [
{inputs}
]
output [
{outputs}
]
dynamic_batching {{
  preferred_batch_size: [ {", ".join(map(str, PREFERRED_BATCH_SIZES))} ]
  max_queue_delay_microseconds: {MAX_QUEUE_DELAY_US}
}}
instance_group [
  {{
    count: 1
    kind: KIND_GPU
  }}
]
optimization {{
  execution_accelerators {{
    gpu_execution_accelerator: [
      {{
        name: "tensorrt"
        parameters {{ key: "precision_mode" value: "FP16" }}
        parameters {{ key: "max_workspace_size_bytes" value: "1073741824" }}
        parameters {{ key: "trt_engine_cache_enable" value: "1" }}
      }}
    ]
  }}
}}
"""


def write_model(repo: Path, preset: str, graph: str, onnx_path: Path) -> Path:
    """repo/<preset>_<graph>/config.pbtxt and repo/<preset>_<graph>/1/model.onnx; returns the model dir."""
    name = model_name(preset, graph)
    model_dir = repo / name
    (model_dir / "1").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(onnx_path, model_dir / "1" / "model.onnx")
    (model_dir / "config.pbtxt").write_text(config_pbtxt(onnx.load(str(onnx_path), load_external_data=False), name))
    return model_dir


def write_repository(repo: str | Path, preset: str, graphs: dict[str, Path]) -> list[Path]:
    """One Triton model per exported fp32 graph of a preset (Triton's TensorRT accelerator makes the fp16 engine)."""
    return [write_model(Path(repo), preset, g, p) for g, p in graphs.items()]
