"""The seam between the HTTP layer and the graphs of one preset: setup, decode, batch, predict, unbatch, encode.

No FastAPI here. `decode` turns wire arrays and parameters into a validated `Job`; `batch`/`predict`/`unbatch`
run a list of compatible jobs as one engine call (in the batcher's worker thread); `encode` picks each job's
outputs. Which graph serves which cost source is the only per-preset knowledge.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from export.manifest import MANIFEST, verify
from service.convert import all_finite, cast
from service.engine import Engine, TensorSpec
from service.errors import bad_request, unprocessable
from service.settings import Settings

log = logging.getLogger("plans.model")

SOURCE_GRAPHS = {  # cost_source -> graph file, per preset
    "wote": {"learned": "learned", "rule": "rule", "residual": "residual"},
    "resworld": {"learned": "coupler"},
}
STYLE_GRAPH = "style"
OPTIONAL = ("style", "scores")  # style: from history; scores: zeros
PARAMETERS = ("lambda", "cost_source", "outputs", "output_dtype")
OUTPUT_DTYPES = ("float32", "float16")
HIDDEN_BY_DEFAULT = ("cost_logits",)
MAX_SEMANTIC = 4096  # the export's largest semantic raster side
F32_MAX = float(np.finfo(np.float32).max)  # lambda travels to the graph as float32
METRIC_OUTPUT = "cost_map"  # always computed: the per-channel mean cost metric reads it


@dataclass(frozen=True)
class Params:
    """The request parameters, validated."""

    cost_source: str = "learned"
    lam: float = 1.0
    outputs: tuple[str, ...] = ()
    output_dtype: str = "float32"


@dataclass(eq=False)
class Job:
    """One decoded request: graph feeds (style may wait for history), batch size, what to return."""

    graph: str
    feeds: dict[str, np.ndarray]
    history: np.ndarray | None
    batch_size: int
    params: Params
    key: tuple = field(default=())  # requests with equal keys can share an engine call


class ModelAPI:
    """One preset (`wote` or `resworld`): its engines and the wire <-> array logic around them."""

    def __init__(self, name: str, settings: Settings) -> None:
        self.name = name
        self.settings = settings
        self.sources = SOURCE_GRAPHS[name]
        self.engines: dict[str, Engine] = {}
        anchors, history = (1, settings.max_anchors, "anchors"), (2, settings.max_history, "history length")
        self.dim_limits = {  # input -> axis -> (low, high, what): the export's dynamic ranges, tightened by settings
            "anchors": {1: anchors}, "scores": {1: anchors}, "history": {1: history},
            "semantic": {1: (2, MAX_SEMANTIC, "semantic rows"), 2: (2, MAX_SEMANTIC, "semantic columns")},
        }

    # -- setup ---------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Check the files against the export's manifest (when there is one), then load and warm every graph."""
        s = self.settings
        if (s.model_dir / self.name / MANIFEST).is_file():
            verify(s.model_dir / self.name)  # IntegrityError names a missing, truncated or altered file
        else:
            log.warning("%s: no %s in %s: graph files not checked against their sha256", self.name, MANIFEST, s.model_dir / self.name)
        for graph in (STYLE_GRAPH, *self.sources.values()):
            path = s.graph_path(self.name, graph)
            if not path.is_file():
                raise FileNotFoundError(f"{path} is missing: export the {self.name} preset to {s.model_dir} (make run does)")
            self.engines[graph] = Engine(path, providers=s.providers, threads=s.threads, optimization=s.optimization, warmup=s.warmup)
        log.info("%s: graphs %s on %s", self.name, ", ".join(self.engines), self.provider)

    @property
    def provider(self) -> str:
        return self.engines[STYLE_GRAPH].provider if self.engines else ""

    @property
    def config(self) -> dict[str, Any]:
        return self.engines[STYLE_GRAPH].config

    def input_specs(self) -> dict[str, TensorSpec]:
        """Every input any graph of the preset takes (lam excluded: it is a parameter), plus history."""
        return {n: s for e in self.engines.values() for n, s in e.inputs.items() if n != "lam"}

    def output_specs(self) -> dict[str, TensorSpec]:
        return {n: s for g in self.sources.values() for n, s in self.engines[g].outputs.items()}

    # -- decode --------------------------------------------------------------------------------------
    def parse_parameters(self, parameters: object) -> Params:
        """Validate the request's `parameters` map against this preset."""
        if parameters is None:
            parameters = {}
        if not isinstance(parameters, dict):
            raise bad_request(f"parameters: expected a map, got {type(parameters).__name__}")
        unknown = sorted(map(str, set(parameters) - set(PARAMETERS)))  # msgpack keys may be bytes too
        if unknown:
            raise bad_request(f"parameters.{unknown[0]}: unknown parameter; expected some of {', '.join(PARAMETERS)}")
        source = parameters.get("cost_source", "learned")
        if not isinstance(source, str) or source not in self.sources:
            raise bad_request(f"parameters.cost_source: {self.name} serves {', '.join(self.sources)}, got {source!r}")
        engine = self.engines[self.sources[source]]
        lam = parameters.get("lambda", 1.0)
        if "lambda" in parameters and "lam" not in engine.inputs:
            raise bad_request(f"parameters.lambda: {self.name} has no reward fusion to weight")
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not abs(lam) <= F32_MAX:  # exact for big ints, False for NaN
            raise bad_request(f"parameters.lambda: expected a finite number, got {lam!r}")
        outputs = parameters.get("outputs")
        if outputs is None:
            outputs = [n for n in engine.outputs if n not in HIDDEN_BY_DEFAULT]
        if not isinstance(outputs, list) or not outputs or not all(isinstance(o, str) for o in outputs):
            raise bad_request(f"parameters.outputs: expected a non-empty list of output names, got {outputs!r}")
        unknown = [o for o in outputs if o not in engine.outputs]
        if unknown:
            raise bad_request(f"parameters.outputs: {unknown[0]!r} is not an output of {self.name}; expected some of {', '.join(engine.outputs)}")
        dtype = parameters.get("output_dtype", "float32")
        if dtype not in OUTPUT_DTYPES:
            raise bad_request(f"parameters.output_dtype: expected one of {', '.join(OUTPUT_DTYPES)}, got {dtype!r}")
        return Params(source, float(lam), tuple(dict.fromkeys(outputs)), dtype)

    def decode(self, arrays: dict[str, np.ndarray], params: Params) -> Job:
        """Wire arrays -> a validated job for the graph of `params.cost_source`."""
        graph = self.sources[params.cost_source]
        specs = self.engines[graph].inputs
        known = self.input_specs()
        unknown = sorted(set(arrays) - set(known))
        if unknown:
            raise bad_request(f"inputs.{unknown[0]}: unknown input; {self.name} takes {', '.join(known)}")
        if "style" in specs and "style" not in arrays and "history" not in arrays:
            raise bad_request("inputs.style: missing; send style or history (the style graph computes it)")
        missing = [n for n in specs if n not in arrays and n not in OPTIONAL and n != "lam"]
        if missing:
            raise bad_request(f"inputs.{missing[0]}: missing; {self.name} with cost_source={params.cost_source} needs {', '.join(n for n in specs if n != 'lam')}")
        feeds = {n: self._checked(n, arrays[n], specs[n]) for n in specs if n in arrays}
        history = None
        if "style" in specs and "style" not in feeds:
            history = self._checked("history", arrays["history"], self.engines[STYLE_GRAPH].inputs["history"])
        batch = self._batch_size(feeds, history)
        if "scores" in specs and "scores" not in feeds:
            feeds["scores"] = np.zeros((batch, feeds["anchors"].shape[1]), np.float32)
        if "lam" in specs:
            feeds["lam"] = np.full((batch,), params.lam, np.float32)
        key = (graph, *sorted((n, a.shape[1:]) for n, a in feeds.items() if n != "style"))  # style may come later
        return Job(graph, feeds, history, batch, params, key)

    def _checked(self, name: str, arr: np.ndarray, spec: TensorSpec) -> np.ndarray:
        """Cast and check one input against its graph spec: dtype, rank, fixed dims, finiteness, limits."""
        field_ = f"inputs.{name}"
        arr = self._cast(field_, arr, spec)
        if name == "anchors" and arr.ndim == 4 and arr.shape[-1] == 3:
            arr = np.ascontiguousarray(arr[..., :2])  # (B, A, T, 3) -> (B, A, T, 2): heading is not sampled
        if arr.ndim != len(spec.shape) or any(d is not None and d != n for d, n in zip(spec.shape, arr.shape)):
            want = ["B" if i == 0 else ("*" if d is None else d) for i, d in enumerate(spec.shape)]
            raise unprocessable(f"{field_}: shape {list(arr.shape)}, {self.name} expects {want}".replace("'", ""))
        if arr.shape[0] == 0:
            raise unprocessable(f"{field_}: empty batch (shape {list(arr.shape)})")
        if arr.shape[0] > self.settings.max_batch_size:
            raise unprocessable(f"{field_}: batch {arr.shape[0]} over max_batch_size {self.settings.max_batch_size}")
        for axis, (low, high, what) in self.dim_limits.get(name, {}).items():
            if not low <= arr.shape[axis] <= high:
                raise unprocessable(f"{field_}: {what} {arr.shape[axis]} (axis {axis}), expected {low} to {high}")
        if arr.dtype.kind == "f" and not all_finite(arr):
            raise unprocessable(f"{field_}: contains NaN or Inf")
        return arr

    @staticmethod
    def _cast(field_: str, arr: np.ndarray, spec: TensorSpec) -> np.ndarray:
        """Wire dtype -> graph dtype: exact, float16 bev, or a nested list (float64) of fitting values."""
        want = np.dtype(spec.dtype)
        if arr.dtype == want:
            return arr
        if spec.name == "bev" and arr.dtype == np.float16:
            return cast(arr, np.float32)  # converted once, on arrival
        if arr.dtype == np.float64 and want.kind == "f":
            return arr.astype(want)
        if arr.dtype == np.float64 and want.kind == "u":
            info = np.iinfo(want)
            if arr.size and (np.any(arr != np.round(arr)) or arr.min() < info.min or arr.max() > info.max):
                raise unprocessable(f"{field_}: nested list must hold integers in [{info.min}, {info.max}] for {want.name}")
            return arr.astype(want)
        raise unprocessable(f"{field_}.dtype: expected {spec.dtype}{' (or float16)' if spec.name == 'bev' else ''}, got {arr.dtype.name}")

    @staticmethod
    def _batch_size(feeds: dict[str, np.ndarray], history: np.ndarray | None) -> int:
        """The one batch size B of all inputs, and one anchor count A for anchors and scores."""
        arrays = {**feeds, **({"history": history} if history is not None else {})}
        sizes = {n: a.shape[0] for n, a in arrays.items()}
        batch = next(iter(sizes.values()))
        for name, b in sizes.items():
            if b != batch:
                raise unprocessable(f"inputs.{name}: batch {b} disagrees with {next(iter(sizes))}'s batch {batch}")
        if "scores" in feeds and feeds["scores"].shape[1] != feeds["anchors"].shape[1]:
            raise unprocessable(f"inputs.scores: {feeds['scores'].shape[1]} anchors, but inputs.anchors has {feeds['anchors'].shape[1]}")
        return batch

    # -- batch / predict / unbatch (worker thread) ---------------------------------------------------
    def batch(self, jobs: list[Job]) -> dict[str, np.ndarray]:
        """Complete each job's style from its history, then stack the feeds of compatible jobs along B."""
        for job in jobs:
            if job.history is not None:
                job.feeds["style"] = self.engines[STYLE_GRAPH].run({"history": job.history}, ["style"])["style"]
                job.history = None
        if len(jobs) == 1:
            return jobs[0].feeds
        return {n: np.concatenate([j.feeds[n] for j in jobs]) for n in jobs[0].feeds}

    def predict(self, graph: str, feeds: dict[str, np.ndarray], jobs: list[Job]) -> dict[str, np.ndarray]:
        """One engine call with the union of the jobs' outputs (and the metric's cost map)."""
        names = dict.fromkeys(o for j in jobs for o in j.params.outputs)
        if METRIC_OUTPUT in self.engines[graph].outputs:
            names[METRIC_OUTPUT] = None
        return self.engines[graph].run(feeds, list(names))

    def unbatch(self, outputs: dict[str, np.ndarray], jobs: list[Job]) -> list[dict[str, np.ndarray]]:
        """Split the batch's outputs back, one dict per job, checking that every job gets its own rows."""
        bounds = np.cumsum([0] + [j.batch_size for j in jobs])
        answers = [{n: a[lo:hi] for n, a in outputs.items()} for lo, hi in zip(bounds[:-1], bounds[1:])]
        if len(answers) != len(jobs) or any(a.shape[0] != bounds[-1] for a in outputs.values()):
            raise RuntimeError(f"{self.name}: unbatch made {len(answers)} answers for {len(jobs)} jobs")
        return answers

    def run_jobs(self, jobs: list[Job]) -> list[dict[str, np.ndarray]]:
        """batch -> predict -> unbatch for a list of jobs sharing one key."""
        return self.unbatch(self.predict(jobs[0].graph, self.batch(jobs), jobs), jobs)

    # -- encode --------------------------------------------------------------------------------------
    @staticmethod
    def encode(arrays: dict[str, np.ndarray], params: Params) -> dict[str, np.ndarray]:
        """The job's requested outputs, float outputs in its output dtype."""
        want = np.dtype(params.output_dtype)
        return {n: cast(arrays[n], want) if arrays[n].dtype.kind == "f" else arrays[n] for n in params.outputs}
