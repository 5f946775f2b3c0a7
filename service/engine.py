"""One exported graph in an ONNX Runtime session: its signature, metadata, provider and `run`."""

from __future__ import annotations

import contextlib
import functools
import io
import json
import logging
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from service.dtypes import ORT_TO_NUMPY
from service.ort_names import CPU, CUDA, DEFAULT_PROVIDERS, OPT_LEVEL_NAMES, TENSORRT  # noqa: F401 (re-exported)

log = logging.getLogger("plans.engine")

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


def _spec(arg) -> TensorSpec:
    shape = tuple(d if isinstance(d, int) else None for d in arg.shape)
    names = tuple(d if isinstance(d, str) else None for d in arg.shape)
    return TensorSpec(arg.name, ORT_TO_NUMPY[arg.type], shape, names)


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
    path: Path, opts: ort.SessionOptions, providers: list[str], options: Mapping[str, dict[str, str]]
) -> ort.InferenceSession:
    """An InferenceSession, with ModelLoadError naming the file for a missing, truncated or non-ONNX one."""
    if not path.is_file():
        raise ModelLoadError(f"{path}: model file not found")
    try:
        return ort.InferenceSession(
            str(path),
            sess_options=opts,
            providers=providers,
            provider_options=[dict(options.get(p, {})) for p in providers],
        )
    except Exception as e:  # onnxruntime raises InvalidProtobuf, Fail, InvalidGraph, ... without the path
        raise ModelLoadError(f"{path}: not a loadable ONNX model (truncated, corrupt or another format): {e}") from e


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
        provider_options: Mapping[str, dict[str, str]] | None = None,
        wide_threads: int = 0,
    ) -> None:
        """`provider_options`: ONNX Runtime's options of each provider by name (the service passes none; the GPU
        benchmark, bench/gpu_engine.py, does). `wide_threads` > `threads` > 0: a second session with that many
        threads, for `run(..., wide=True)` (a lone request on an idle server: every core for it)."""
        self.path = Path(path)
        self.threads, self.optimization, self.spin = threads, optimization, spin
        self.provider_options = dict(provider_options or {})
        self.requested = select_providers(providers)
        self.session = open_session(self.path, self._options(threads), self.requested, self.provider_options)
        wide = 0 < threads < wide_threads and self.session.get_providers()[0] == CPU
        self.wide_threads = wide_threads if wide else 0
        self.wide = open_session(self.path, self._options(wide_threads), self.requested, {}) if wide else None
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
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.config = json.loads(self.metadata.get("config", "{}"))
        self.preset = self.metadata.get("preset", "")
        self.graph = self.metadata.get("graph", self.path.stem)
        self.inputs = {a.name: _spec(a) for a in self.session.get_inputs()}
        self.outputs = {a.name: _spec(a) for a in self.session.get_outputs()}
        if warmup:
            self.run(self.example_feeds())
            if self.wide is not None:
                self.run(self.example_feeds(), wide=True)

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
            "threads": self.threads,
            "wide_threads": self.wide_threads,
            "spin": self.spin,
            "optimization": self.optimization,
            "provider_options": self.provider_options,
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

    def _options(self, threads: int) -> ort.SessionOptions:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = OPT_LEVELS[self.optimization]
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # ORT's intra-op pool spins between ops by default: under load that takes the cores the event loop needs
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.spin else "0")
        return opts

    def run(
        self, feeds: dict[str, np.ndarray], outputs: Sequence[str] | None = None, wide: bool = False
    ) -> dict[str, np.ndarray]:
        """Run on numpy inputs named as the contract says; returns the requested outputs (default: all). `wide`:
        on the session with `wide_threads`, when there is one."""
        names = list(outputs) if outputs is not None else list(self.outputs)
        session = self.wide if wide and self.wide is not None else self.session
        return dict(zip(names, session.run(names, feeds), strict=True))
