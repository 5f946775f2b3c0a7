"""Every protocol decodes into one `Request` and encodes one answer from it (`request.py`).

`v1.py` (msgpack or JSON tensors), `v2.py` (KServe V2 / Open Inference Protocol over HTTP, binary tensor data and
system shared memory) and `grpc.py` (the same protocol's ModelInfer) each have `from_*`, which checks every size and
parses the parameters once against the served model, and `to_*`, which writes the outputs as that protocol does.
V2 and gRPC share the tensor checks (`v2.decode_input`, `v2.requested_outputs`, `v2.place`); no protocol module
reaches into another's private names. Nothing here imports FastAPI or the engine.
"""
