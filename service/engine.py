"""One exported graph in an ONNX Runtime session: its signature, metadata, provider and `run`."""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import onnxruntime as ort

log = logging.getLogger("plans.engine")

ORT_DTYPES = {"tensor(float)": "float32", "tensor(float16)": "float16", "tensor(uint8)": "uint8", "tensor(int64)": "int64"}
OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}
DEFAULT_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
WARMUP_DIMS = {"batch": 1, "history_len": 8}  # symbolic dims -> sizes for the warm-up run


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output: name, numpy dtype name, shape with None for dynamic axes."""

    name: str
    dtype: str
    shape: tuple[int | None, ...]
    dim_names: tuple[str | None, ...]


def _spec(arg) -> TensorSpec:
    shape = tuple(d if isinstance(d, int) else None for d in arg.shape)
    names = tuple(d if isinstance(d, str) else None for d in arg.shape)
    return TensorSpec(arg.name, ORT_DTYPES[arg.type], shape, names)


def select_providers(requested: Sequence[str]) -> list[str]:
    """The requested providers, in order, that this onnxruntime build offers (CPU always last resort)."""
    available = set(ort.get_available_providers())
    chosen = [p for p in requested if p in available]
    missing = [p for p in requested if p not in available]
    if missing:
        log.info("providers not offered by this onnxruntime build, skipped: %s", ", ".join(missing))
    return chosen or ["CPUExecutionProvider"]


class Engine:
    """An ONNX Runtime session over one PLAN-S graph file."""

    def __init__(
        self,
        path: str | Path,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        threads: int = 0,
        optimization: str = "all",
        warmup: bool = True,
    ) -> None:
        self.path = Path(path)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = OPT_LEVELS[optimization]
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.requested = select_providers(providers)
        self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=self.requested)
        self.provider = self.session.get_providers()[0]
        if self.provider != self.requested[0]:
            log.warning("%s: asked for %s but ONNX Runtime runs it on %s (libraries missing?)", self.path, self.requested[0], self.provider)
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.config = json.loads(self.metadata.get("config", "{}"))
        self.preset = self.metadata.get("preset", "")
        self.graph = self.metadata.get("graph", self.path.stem)
        self.inputs = {a.name: _spec(a) for a in self.session.get_inputs()}
        self.outputs = {a.name: _spec(a) for a in self.session.get_outputs()}
        if warmup:
            self.run(self.example_feeds())

    def example_feeds(self, batch: int = 1) -> dict[str, np.ndarray]:
        """Zero inputs of the graph's own shapes: for the warm-up run and smoke checks."""
        dims = WARMUP_DIMS | {"batch": batch, "anchors": int(self.config.get("num_anchors", 8))}
        return {
            s.name: np.zeros([d if d is not None else dims.get(n, 1) for d, n in zip(s.shape, s.dim_names)], dtype=s.dtype)
            for s in self.inputs.values()
        }

    def run(self, feeds: dict[str, np.ndarray], outputs: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Run on numpy inputs named as the contract says; returns the requested outputs (default: all)."""
        names = list(outputs) if outputs is not None else list(self.outputs)
        return dict(zip(names, self.session.run(names, feeds)))
