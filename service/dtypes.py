"""The one table of tensor data types: each wire dtype's numpy name, KServe V2 name, ONNX Runtime type string,
gRPC typed-contents field (None: raw bytes only) and Triton model-configuration name. Every protocol, the engine,
the model configuration and the OpenAPI document read it."""

from __future__ import annotations

from typing import NamedTuple

from model.contract import WIRE_DTYPES


class DType(NamedTuple):
    numpy: str
    v2: str
    ort: str
    grpc_contents: str | None
    config: str  # Triton's model_config.proto DataType


DTYPES = (
    DType("float32", "FP32", "tensor(float)", "fp32_contents", "TYPE_FP32"),
    DType("float16", "FP16", "tensor(float16)", None, "TYPE_FP16"),  # protobuf has no 16-bit field: FP16 travels raw
    DType("uint8", "UINT8", "tensor(uint8)", "uint_contents", "TYPE_UINT8"),
    DType("int64", "INT64", "tensor(int64)", "int64_contents", "TYPE_INT64"),
)
assert tuple(d.numpy for d in DTYPES) == WIRE_DTYPES, "the table must list the contract's wire dtypes, in order"
V2_TO_NUMPY = {d.v2: d.numpy for d in DTYPES}
NUMPY_TO_V2 = {d.numpy: d.v2 for d in DTYPES}
ORT_TO_NUMPY = {d.ort: d.numpy for d in DTYPES}
NUMPY_TO_CONFIG = {d.numpy: d.config for d in DTYPES}
GRPC_CONTENTS = {d.v2: d.grpc_contents for d in DTYPES if d.grpc_contents is not None}
