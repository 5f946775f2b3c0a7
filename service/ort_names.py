"""ONNX Runtime's names that the settings accept, importable without onnxruntime.

Settings validate names only; whether a provider can really run here is the engine's question, asked when it
starts (`service.engine.select_providers`), so that parsing settings never loads onnxruntime or a GPU library.
"""

from __future__ import annotations

TENSORRT, CUDA, CPU = "TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"
DEFAULT_PROVIDERS = (TENSORRT, CUDA, CPU)
OPT_LEVEL_NAMES = ("disable", "basic", "extended", "all")  # ORT's GraphOptimizationLevel, weakest first
