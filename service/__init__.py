"""The PLAN-S inference service: ONNX Runtime engines behind FastAPI. Never imports torch."""
