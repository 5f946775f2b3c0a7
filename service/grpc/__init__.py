"""The Open Inference Protocol (KServe V2) over gRPC, beside HTTP, on the same runtime (no torch here)."""
