"""One exported graph in an ONNX Runtime session: its signature, metadata, provider and `run`."""

from __future__ import annotations

import contextlib
import functools
import io
import json
import logging
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from service.ort_names import CPU, CUDA, DEFAULT_PROVIDERS, OPT_LEVEL_NAMES, TENSORRT  # noqa: F401 (re-exported)

log = logging.getLogger("plans.engine")

ORT_DTYPES = {
    "tensor(float)": "float32",
    "tensor(float16)": "float16",
    "tensor(uint8)": "uint8",
    "tensor(int64)": "int64",
}
OPT_LEVELS = dict(
    zip(
        OPT_LEVEL_NAMES,
        (
            ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        ),
        strict=True,
    )
)
CONV_ALGO_SEARCH = ("EXHAUSTIVE", "HEURISTIC", "DEFAULT")
WARMUP_DIMS = {"batch": 1, "history_len": 8}  # symbolic dims -> sizes for the warm-up run (+ config sizes)


class ModelLoadError(RuntimeError):
    """A model file that is missing, truncated or not ONNX: the message names the file."""


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output: name, numpy dtype name, shape with None for dynamic axes."""

    name: str
    dtype: str
    shape: tuple[int | None, ...]
    dim_names: tuple[str | None, ...]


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


def _spec(arg) -> TensorSpec:
    shape = tuple(d if isinstance(d, int) else None for d in arg.shape)
    names = tuple(d if isinstance(d, str) else None for d in arg.shape)
    return TensorSpec(arg.name, ORT_DTYPES[arg.type], shape, names)


# An ONNX graph y = Identity(x), x float[1], opset 13, IR 8: serialized by onnx.helper once (service/ does not
# build graphs); tests/service/test_providers.py rebuilds it to check these bytes.
PROBE_GRAPH = (
    b'\x08\x08:;\n\x10\n\x01x\x12\x01y"\x08Identity\x12\x05probeZ\x0f\n\x01x\x12\n\n\x08\x08\x01\x12\x04'
    b"\n\x02\x08\x01b\x0f\n\x01y\x12\n\n\x08\x08\x01\x12\x04\n\x02\x08\x01B\x04\n\x00\x10\r"
)
ORT_WARNING, ORT_FATAL = 2, 4  # ONNX Runtime log severities: its default, and the quietest
_probe_lock = threading.Lock()
_warned: set[str] = set()


@functools.cache
def creatable(provider: str) -> bool:
    """Whether a session on `provider` can be created here, probed once per process without log noise.

    `ort.get_available_providers()` lists what the build contains (CUDA and TensorRT for onnxruntime-gpu even
    on a machine without a GPU); only creating a session tells whether the libraries and a device are there.
    """
    if provider == CPU or provider not in ort.get_available_providers():
        return provider == CPU
    opts = ort.SessionOptions()
    opts.log_severity_level = ORT_FATAL
    with _probe_lock, contextlib.redirect_stdout(io.StringIO()):  # ORT prints "EP Error ... Falling back" on stdout
        ort.set_default_logger_severity(ORT_FATAL)  # library-load failures log through the default logger
        try:
            session = ort.InferenceSession(PROBE_GRAPH, sess_options=opts, providers=[provider])
            return provider in session.get_providers()
        except Exception:  # a provider that fails outright rather than falling back
            return False
        finally:
            ort.set_default_logger_severity(ORT_WARNING)


def usable_providers() -> list[str]:
    """The default provider list: those of DEFAULT_PROVIDERS that this machine can run."""
    return [p for p in DEFAULT_PROVIDERS if creatable(p)]


def select_providers(requested: Sequence[str]) -> list[str]:
    """The requested providers, in order, that this machine can run (else CPU), so that ONNX Runtime never tries
    one that fails and logs it; one warning line per process for the providers asked for and skipped."""
    chosen = [p for p in requested if creatable(p)] or [CPU]
    skipped = [p for p in requested if p not in chosen and p not in _warned]
    if skipped:
        _warned.update(skipped)
        log.warning(
            "providers asked for but not usable on this machine (no GPU, or its libraries missing): %s; running on %s",
            ", ".join(skipped),
            chosen[0],
        )
    else:
        log.debug("providers: %s", ", ".join(chosen))
    return chosen


def open_session(
    path: Path, opts: ort.SessionOptions, providers: list[str], options: ProviderOptions
) -> ort.InferenceSession:
    """An InferenceSession, with ModelLoadError naming the file for a missing, truncated or non-ONNX one."""
    if not path.is_file():
        raise ModelLoadError(f"{path}: model file not found")
    try:
        return ort.InferenceSession(
            str(path),
            sess_options=opts,
            providers=providers,
            provider_options=[options.for_provider(p) for p in providers],
        )
    except Exception as e:  # onnxruntime raises InvalidProtobuf, Fail, InvalidGraph, ... without the path
        raise ModelLoadError(f"{path}: not a loadable ONNX model (truncated, corrupt or another format): {e}") from e


class _Binding:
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


class Engine:
    """An ONNX Runtime session over one PLAN-S graph file."""

    def __init__(
        self,
        path: str | Path,
        providers: Sequence[str] = (CPU,),
        threads: int = 0,
        spin: bool = True,
        optimization: str = "all",
        warmup: bool = True,
        options: ProviderOptions = ProviderOptions(),
    ) -> None:
        self.path = Path(path)
        self.options, self.threads, self.optimization = options, threads, optimization
        opts = ort.SessionOptions()
        opts.graph_optimization_level = OPT_LEVELS[optimization]
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # ORT's intra-op pool spins between ops by default: under load that takes the cores the event loop needs
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        self.spin = spin
        self.requested = select_providers(providers)
        self.session = open_session(self.path, opts, self.requested, options)
        self.active_providers = self.session.get_providers()
        self.provider = self.active_providers[0]
        self.fallback = self.provider != self.requested[0]
        if self.fallback:
            log.warning(
                "%s: asked for %s but ONNX Runtime runs it on %s (GPU libraries missing?)",
                self.path,
                self.requested[0],
                self.provider,
            )
        self.cuda_graph = options.cuda_graph and self.provider == CUDA
        if options.cuda_graph and not self.cuda_graph:
            log.warning(
                "%s: CUDA graphs asked for but the provider is %s: run_bound uses plain IO binding",
                self.path,
                self.provider,
            )
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.config = json.loads(self.metadata.get("config", "{}"))
        self.preset = self.metadata.get("preset", "")
        self.graph = self.metadata.get("graph", self.path.stem)
        self.inputs = {a.name: _spec(a) for a in self.session.get_inputs()}
        self.outputs = {a.name: _spec(a) for a in self.session.get_outputs()}
        self._bound: _Binding | None = None
        if warmup and not self.cuda_graph:  # with CUDA graphs the first run_bound call is the warm-up and capture
            self.run(self.example_feeds())

    def describe(self) -> dict[str, Any]:
        """What this engine is and runs on, honestly: the provider in use, and whether it fell back."""
        return {
            "path": str(self.path),
            "preset": self.preset,
            "graph": self.graph,
            "variant": self.metadata.get("variant", ""),
            "provider": self.provider,
            "active_providers": list(self.active_providers),
            "requested_providers": list(self.requested),
            "fallback": self.fallback,
            "cuda_graph": self.cuda_graph,
            "threads": self.threads,
            "spin": self.spin,
            "optimization": self.optimization,
            "options": asdict(self.options),
        }

    def example_feeds(self, batch: int = 1) -> dict[str, np.ndarray]:
        """Zero inputs of the graph's own shapes: for the warm-up run and smoke checks."""
        sizes = {k: int(v) for k, v in self.config.items() if k in ("semantic_h", "semantic_w")}
        dims = WARMUP_DIMS | sizes | {"batch": batch, "anchors": int(self.config.get("num_anchors", 8))}
        return {
            s.name: np.zeros(
                [d if d is not None else dims.get(n, 1) for d, n in zip(s.shape, s.dim_names, strict=True)],
                dtype=s.dtype,
            )
            for s in self.inputs.values()
        }

    def run(self, feeds: dict[str, np.ndarray], outputs: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Run on numpy inputs named as the contract says; returns the requested outputs (default: all)."""
        names = list(outputs) if outputs is not None else list(self.outputs)
        return dict(zip(names, self.session.run(names, feeds), strict=True))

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
        key = _Binding.signature(feeds, names)
        if self._bound is None or self._bound.key != key:
            if self._bound is not None and self.cuda_graph:
                raise ValueError(
                    f"{self.path}: CUDA graph captured for {self._bound.key}, got {key}; use one engine per shape"
                )
            device = "cuda" if self.provider in (CUDA, TENSORRT) else "cpu"
            self._bound = _Binding(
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
