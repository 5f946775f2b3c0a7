"""The protocol's message classes, built from the committed descriptor in a pool of their own.

A private pool, not protobuf's default one: tritonclient registers its own `inference.*` messages there,
and a process holding both (a test, a benchmark driving us with tritonclient) must not see a clash.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from service.grpc.descriptor import SERIALIZED

SERVICE = "inference.GRPCInferenceService"
POOL = descriptor_pool.DescriptorPool()
POOL.Add(descriptor_pb2.FileDescriptorProto.FromString(SERIALIZED))


def message(name: str) -> Any:  # a protobuf class made at run time: no static attributes
    """The class of `inference.<name>`."""
    return message_factory.GetMessageClass(POOL.FindMessageTypeByName(f"inference.{name}"))


def rpc_types(method: str) -> tuple[Any, Any]:
    """(request class, response class) of one RPC of the service."""
    rpc = POOL.FindServiceByName(SERVICE).FindMethodByName(method)
    return message_factory.GetMessageClass(rpc.input_type), message_factory.GetMessageClass(rpc.output_type)


ModelInferRequest = message("ModelInferRequest")
ModelInferResponse = message("ModelInferResponse")
InferParameter = message("InferParameter")
