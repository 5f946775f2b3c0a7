"""ONNX export of the PLAN-S graphs, their verification and the Triton model repository."""
