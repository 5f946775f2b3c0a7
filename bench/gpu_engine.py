"""The GPU benchmark's engine (bench/gpu.py): ONNX Runtime's CUDA and TensorRT options, and runs through IO
binding with fixed device buffers (CUDA graphs need them). The service has no use for either: it runs every batch
through `Engine.run`, so they live here, beside the one program that times them."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from service.engine import CPU, CUDA, TENSORRT, Engine

log = logging.getLogger("plans.bench.gpu")
CONV_ALGO_SEARCH = ("EXHAUSTIVE", "HEURISTIC", "DEFAULT")


@dataclass(frozen=True)
class ProviderOptions:
    """Options of the GPU providers; ignored by a provider that is not in use."""

    device_id: int = 0
    cudnn_conv_algo_search: str = "HEURISTIC"  # EXHAUSTIVE | HEURISTIC | DEFAULT
    cuda_graph: bool = False  # CUDA only: capture a CUDA graph on the first run_bound call (fixed shapes)
    trt_fp16: bool = True  # TensorRT: build fp16 engines
    trt_cache_dir: str | None = None  # TensorRT: engine cache dir (engines are rebuilt each start without it)

    def __post_init__(self) -> None:
        if self.cudnn_conv_algo_search not in CONV_ALGO_SEARCH:
            raise ValueError(
                f"cudnn_conv_algo_search={self.cudnn_conv_algo_search!r}; expected one of {CONV_ALGO_SEARCH}"
            )

    def for_provider(self, name: str) -> dict[str, str]:
        """The ONNX Runtime provider-options dict of one provider."""
        if name == CUDA:
            return {
                "device_id": str(self.device_id),
                "cudnn_conv_algo_search": self.cudnn_conv_algo_search,
                "enable_cuda_graph": "1" if self.cuda_graph else "0",
            }
        if name == TENSORRT:
            cache = (
                {"trt_engine_cache_enable": "True", "trt_engine_cache_path": self.trt_cache_dir}
                if self.trt_cache_dir
                else {}
            )
            return {"device_id": str(self.device_id), "trt_fp16_enable": "True" if self.trt_fp16 else "False", **cache}
        return {}


class Binding:
    """Inputs and outputs of one shape signature bound to fixed buffers on a device (ORT IO binding)."""

    def __init__(
        self,
        session: ort.InferenceSession,
        feeds: dict[str, np.ndarray],
        outputs: list[str],
        shapes: dict[str, tuple[int, ...]],
        dtypes: dict[str, str],
        device: str,
        device_id: int,
    ) -> None:
        self.key = self.signature(feeds, outputs)
        self.binding = session.io_binding()
        self.inputs = {
            k: ort.OrtValue.ortvalue_from_numpy(np.array(v, order="C"), device, device_id) for k, v in feeds.items()
        }
        for name, value in self.inputs.items():
            self.binding.bind_ortvalue_input(name, value)
        self.outputs = {}
        for name in outputs:
            self.outputs[name] = ort.OrtValue.ortvalue_from_shape_and_type(
                shapes[name], np.dtype(dtypes[name]), device, device_id
            )
            self.binding.bind_ortvalue_output(name, self.outputs[name])

    @staticmethod
    def signature(feeds: dict[str, np.ndarray], outputs: list[str]) -> tuple:
        return tuple(sorted((k, v.shape, v.dtype.str) for k, v in feeds.items())), tuple(outputs)

    def update(self, feeds: dict[str, np.ndarray]) -> None:
        """Copy new values into the bound input buffers (same addresses, so a captured CUDA graph replays)."""
        for name, value in feeds.items():
            self.inputs[name].update_inplace(np.ascontiguousarray(value))


class BoundEngine(Engine):
    """An Engine with GPU provider options and `run_bound`; with CUDA graphs its first `run_bound` is the warm-up."""

    def __init__(
        self,
        path: str | Path,
        providers: Sequence[str] = (CPU,),
        options: ProviderOptions = ProviderOptions(),
        warmup: bool = True,
    ) -> None:
        want = {p: options.for_provider(p) for p in (CUDA, TENSORRT)}
        super().__init__(path, providers=providers, warmup=False, provider_options=want)
        self.options = options
        self.cuda_graph = options.cuda_graph and self.provider == CUDA
        if options.cuda_graph and not self.cuda_graph:
            log.warning("%s: CUDA graphs asked for but the provider is %s: plain IO binding", self.path, self.provider)
        self._bound: Binding | None = None
        if warmup and not self.cuda_graph:
            self.run(self.example_feeds())

    def output_shapes(self, feeds: dict[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
        """Concrete output shapes for these inputs, from the symbolic dims that inputs and outputs share."""
        # strict=False: the feeds are not checked here; a wrong rank is left to ONNX Runtime to report
        sizes = {n: d for k, v in feeds.items() for n, d in zip(self.inputs[k].dim_names, v.shape, strict=False) if n}
        shapes = {}
        for spec in self.outputs.values():
            unknown = [n for d, n in zip(spec.shape, spec.dim_names, strict=True) if d is None and n not in sizes]
            if unknown:
                raise ValueError(
                    f"output {spec.name!r}: dims {unknown} not fixed by any input; run_bound cannot pre-allocate it"
                )
            shapes[spec.name] = tuple(
                d if d is not None else sizes[str(n)] for d, n in zip(spec.shape, spec.dim_names, strict=True)
            )
        return shapes

    def run_bound(self, feeds: dict[str, np.ndarray], outputs: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """`run` through IO binding with fixed device buffers, reused while the shapes stay the same.

        With CUDA graphs (options.cuda_graph on the CUDA provider) the first call captures the graph
        and the shapes are fixed for the engine's life; other shapes raise ValueError.
        """
        names = list(outputs) if outputs is not None else list(self.outputs)
        key = Binding.signature(feeds, names)
        if self._bound is None or self._bound.key != key:
            if self._bound is not None and self.cuda_graph:
                raise ValueError(
                    f"{self.path}: CUDA graph captured for {self._bound.key}, got {key}; use one engine per shape"
                )
            device = "cuda" if self.provider in (CUDA, TENSORRT) else "cpu"
            self._bound = Binding(
                self.session,
                feeds,
                names,
                self.output_shapes(feeds),
                {n: s.dtype for n, s in self.outputs.items()},
                device,
                self.options.device_id,
            )
        else:
            self._bound.update(feeds)
        self.session.run_with_iobinding(self._bound.binding)
        return {n: np.array(self._bound.outputs[n].numpy()) for n in names}  # copies: the buffers are reused
