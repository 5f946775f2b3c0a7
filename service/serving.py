"""The seam between the server and a preset's graphs: one `ServingAPI` per preset kind.

setup (check and load the graphs) -> parse_parameters and decode (a `Request` -> a validated `Job`) -> batch
(complete the style of jobs that sent history, stack them) -> predict (one engine call) -> unbatch (each job its
rows) -> encode (the outputs a request asked for, in its output dtype). The batcher (service.batching) calls batch,
predict and unbatch on its inference thread; every protocol decodes and encodes through the others. What differs
between presets is declared by the kind: `AnchorScoring` (wote) fuses rewards and draws anchors, `WaypointRegression`
(resworld) draws its waypoints. No FastAPI here, and no knowledge of any protocol.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from model.contract import (
    DEFAULT_COST_SOURCE,
    DEFAULT_LAMBDA,
    DEFAULT_OUTPUT_DTYPE,
    DIM_LABELS,
    DYNAMIC_AXES,
    HIDDEN_BY_DEFAULT,
    LAMBDA_INPUT,
    METRIC_OUTPUT,
    OPTIONAL_INPUTS,
    OUTPUT_DTYPES,
    PARAMETERS,
    SOURCE_GRAPHS,
    STYLE_GRAPH,
    calibration_from_meta,
    dim_ranges_from_meta,
)
from model.manifest import MANIFEST, verify
from service.convert import all_finite, cast
from service.engine import Engine, TensorSpec, usable_providers
from service.errors import bad_request, unprocessable
from service.protocol.request import Params, Request
from service.settings import Settings
from service.shm import Hold

log = logging.getLogger("plans.model")

F32_MAX = float(np.finfo(np.float32).max)  # lambda travels to the graph as float32
Limits = dict[str, dict[int, tuple[int, int, str]]]  # input -> axis -> (low, high, what)
Arrays = dict[str, np.ndarray]


@dataclass(eq=False)
class Job:
    """One decoded request: graph feeds (style may wait for history), its rows, what to return."""

    graph: str
    feeds: Arrays
    history: np.ndarray | None
    samples: int  # the request's rows (B); an engine call may stack several jobs' rows
    params: Params
    key: tuple = field(default=())  # requests with equal keys can share an engine call
    timeout_s: float | None = None  # the request's own deadline (capped by request_timeout_s)
    priority: int = 0  # the request's level (Triton's meaning: 1 is the highest; 0 the default)
    hold: Hold | None = None  # the request's lease on the shared memory its feeds may view


@dataclass(frozen=True)
class Drawing:
    """What render draws for sample 0: trajectories, their fused scores, the chosen one and the native best."""

    trajectories: np.ndarray
    scores: np.ndarray | None
    best: int
    native: int | None


def dim_limits(engines: dict[str, Engine], settings: Settings) -> Limits:
    """The dynamic ranges each loaded graph was exported with (its metadata, else the contract's defaults),
    tightened by settings; where graphs share an input, the tightest of theirs."""
    caps = {"anchors": settings.max_anchors, "history_len": settings.max_history}
    limits: Limits = {}
    for engine in engines.values():
        ranges = dim_ranges_from_meta(engine.metadata)
        for name in engine.inputs.keys() & DYNAMIC_AXES.keys():
            for axis, dim in DYNAMIC_AXES[name].items():
                low, high = ranges[dim]
                high = min(high, caps.get(dim) or high)
                seen_low, seen_high, _ = limits.get(name, {}).get(axis, (low, high, ""))
                limits.setdefault(name, {})[axis] = (max(low, seen_low), min(high, seen_high), DIM_LABELS[dim])
    return limits


class ServingAPI:
    """One served preset: its engines, and request <-> arrays around them."""

    fuses_rewards: ClassVar[bool] = False  # its graphs take lambda (reward-level fusion) and have a calibration
    render_outputs: ClassVar[tuple[str, ...]] = ("cost_map",)  # what render asks the graph for

    def __init__(self, name: str, settings: Settings) -> None:
        self.name = name
        self.settings = settings
        self.sources = SOURCE_GRAPHS[name]
        self.engines: dict[str, Engine] = {}
        self.dim_limits: Limits = {}  # set by setup, from the graphs it loads
        self.calibration: dict[str, dict[str, float]] = {}  # fusing cost source -> its graph's cost_calibration

    # -- setup ---------------------------------------------------------------------------------------
    def check_files(self, quiet: bool = False) -> None:
        """Every graph file present and, when the export wrote a manifest, equal to it; else an error naming it."""
        s = self.settings
        if (s.model_dir / self.name / MANIFEST).is_file():
            verify(s.model_dir / self.name)  # IntegrityError names a missing, truncated or altered file
        elif not quiet:
            log.warning(
                "%s: no %s in %s: graph files not checked against their sha256",
                self.name,
                MANIFEST,
                s.model_dir / self.name,
            )
        for graph in (STYLE_GRAPH, *self.sources.values()):
            path = s.graph_path(self.name, graph)
            if not path.is_file():
                raise FileNotFoundError(
                    f"{path} is missing: export the {self.name} preset to {s.model_dir} (make run does)"
                )

    def setup(self) -> None:
        """Check the files against the export's manifest (when there is one), then load and warm every graph."""
        s = self.settings
        self.check_files()
        for graph in (STYLE_GRAPH, *self.sources.values()):
            self.engines[graph] = Engine(
                s.graph_path(self.name, graph),
                providers=s.providers or usable_providers(),
                threads=s.threads,
                spin=s.spin,
                optimization=s.optimization,
                warmup=s.warmup,
                wide_threads=s.idle_threads,
            )
        self.dim_limits = dim_limits(self.engines, s)
        if self.fuses_rewards:  # published as model metadata; its default_lambda serves a request that names none
            self.calibration = {
                src: calibration_from_meta(self.engines[g].metadata, src) for src, g in self.sources.items()
            }
        log.info("%s: graphs %s on %s", self.name, ", ".join(self.engines), self.provider)

    @property
    def provider(self) -> str:
        return self.engines[STYLE_GRAPH].provider if self.engines else ""

    @property
    def config(self) -> dict[str, Any]:
        return self.engines[STYLE_GRAPH].config

    def input_specs(self) -> dict[str, TensorSpec]:
        """Every input any graph of the preset takes (lambda excluded: it is a parameter), plus history."""
        return {n: s for e in self.engines.values() for n, s in e.inputs.items() if n != LAMBDA_INPUT}

    def output_specs(self) -> dict[str, TensorSpec]:
        return {n: s for g in self.sources.values() for n, s in self.engines[g].outputs.items()}

    # -- decode --------------------------------------------------------------------------------------
    def parse_parameters(self, parameters: object, outputs: list[str] | None = None) -> Params:
        """Validate the request's `parameters` map against this preset; `outputs` (the V2 and gRPC requested
        outputs, when the request lists them) replaces the `outputs` parameter."""
        if parameters is None:
            parameters = {}
        if not isinstance(parameters, dict):
            raise bad_request(f"parameters: expected a map, got {type(parameters).__name__}")
        unknown = sorted(map(str, set(parameters) - set(PARAMETERS)))  # msgpack keys may be bytes too
        if unknown:
            raise bad_request(f"parameters.{unknown[0]}: unknown parameter; expected some of {', '.join(PARAMETERS)}")
        source = parameters.get("cost_source", DEFAULT_COST_SOURCE)
        if not isinstance(source, str) or source not in self.sources:
            raise bad_request(f"parameters.cost_source: {self.name} serves {', '.join(self.sources)}, got {source!r}")
        lam = self._lambda(source, parameters)
        names = self._outputs(source, outputs if outputs is not None else parameters.get("outputs"))
        dtype = parameters.get("output_dtype", DEFAULT_OUTPUT_DTYPE)
        if dtype not in OUTPUT_DTYPES:
            raise bad_request(f"parameters.output_dtype: expected one of {', '.join(OUTPUT_DTYPES)}, got {dtype!r}")
        return Params(source, lam, names, dtype)

    def _lambda(self, source: str, parameters: dict) -> float:
        """The request's lambda, else its source's validated default; only a preset that fuses rewards takes one."""
        if "lambda" in parameters and not self.fuses_rewards:
            raise bad_request(f"parameters.lambda: {self.name} has no reward fusion to weight")
        lam = parameters.get("lambda", self.calibration.get(source, {}).get("default_lambda", DEFAULT_LAMBDA))
        # exact for big ints, False for NaN
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not abs(lam) <= F32_MAX:
            raise bad_request(f"parameters.lambda: expected a finite number, got {lam!r}")
        return float(lam)

    def _outputs(self, source: str, outputs: object) -> tuple[str, ...]:
        """The outputs asked for (default: every output but the hidden ones), each one the source's graph has."""
        engine = self.engines[self.sources[source]]
        if outputs is None:
            outputs = [n for n in engine.outputs if n not in HIDDEN_BY_DEFAULT]
        if not isinstance(outputs, list) or not outputs or not all(isinstance(o, str) for o in outputs):
            raise bad_request(f"parameters.outputs: expected a non-empty list of output names, got {outputs!r}")
        unknown = [o for o in outputs if o not in engine.outputs]
        if unknown:
            raise bad_request(
                f"parameters.outputs: {unknown[0]!r} is not an output of {self.name}; "
                f"expected some of {', '.join(engine.outputs)}"
            )
        return tuple(dict.fromkeys(outputs))

    def decode(self, request: Request) -> Job:
        """A request -> a validated job for the graph of its cost source."""
        arrays, params = request.arrays, request.params
        graph = self.sources[params.cost_source]
        specs = {n: s for n, s in self.engines[graph].inputs.items() if n != LAMBDA_INPUT}
        known = self.input_specs()
        unknown = sorted(set(arrays) - set(known))
        if unknown:
            raise bad_request(f"inputs.{unknown[0]}: unknown input; {self.name} takes {', '.join(known)}")
        if "style" in specs and "style" not in arrays and "history" not in arrays:
            raise bad_request("inputs.style: missing; send style or history (the style graph computes it)")
        missing = [n for n in specs if n not in arrays and n not in OPTIONAL_INPUTS]
        if missing:
            raise bad_request(
                f"inputs.{missing[0]}: missing; {self.name} with cost_source={params.cost_source} "
                f"needs {self._needs(specs)}"
            )
        feeds = {n: self._checked(n, arrays[n], specs[n]) for n in specs if n in arrays}
        history = None
        if "style" in specs and "style" not in feeds:
            history = self._checked("history", arrays["history"], self.engines[STYLE_GRAPH].inputs["history"])
        batch = self._batch_size(feeds, history)
        self.complete(feeds, params, batch)
        key = (graph, *sorted((n, a.shape[1:]) for n, a in feeds.items() if n != "style"))  # style may come later
        return Job(graph, feeds, history, batch, params, key, request.timeout_s, request.priority)

    def complete(self, feeds: Arrays, params: Params, batch: int) -> None:
        """The kind's own feeds beside the request's (AnchorScoring: lambda, and zero scores when none came)."""

    @staticmethod
    def _needs(specs: dict[str, TensorSpec]) -> str:
        """The inputs of a graph in words: the required ones, then the optional ones and what replaces them."""
        words = {"style": "style (or history)", "scores": "scores (optional: zeros)"}
        return ", ".join(words.get(n, n) for n in specs)

    def _checked(self, name: str, arr: np.ndarray, spec: TensorSpec) -> np.ndarray:
        """Check one input against its graph spec, then cast it: rank, fixed dims, limits, dtype, finiteness.

        The shape goes first: a cast (float16 or float64 to float32) costs a pass over the data, spent only on
        an input that fits."""
        field_ = f"inputs.{name}"
        if name == "anchors" and arr.ndim == 4 and arr.shape[-1] == 3:
            arr = arr[..., :2]  # (B, A, T, 3) -> (B, A, T, 2): heading is not sampled (a view; copied below)
        if arr.ndim != len(spec.shape) or any(
            d is not None and d != n for d, n in zip(spec.shape, arr.shape, strict=True)
        ):
            want = ["B" if i == 0 else ("*" if d is None else d) for i, d in enumerate(spec.shape)]
            raise unprocessable(f"{field_}: shape {list(arr.shape)}, {self.name} expects {want}".replace("'", ""))
        if arr.shape[0] == 0:
            raise unprocessable(f"{field_}: empty batch (shape {list(arr.shape)})")
        if arr.shape[0] > self.settings.max_batch_size:
            raise unprocessable(f"{field_}: batch {arr.shape[0]} over max_batch_size {self.settings.max_batch_size}")
        for axis, (low, high, what) in self.dim_limits.get(name, {}).items():
            if not low <= arr.shape[axis] <= high:
                raise unprocessable(f"{field_}: {what} {arr.shape[axis]} (axis {axis}), expected {low} to {high}")
        arr = np.ascontiguousarray(self._cast(field_, arr, spec))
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
            return cast(arr, np.dtype(np.float32))  # converted once, on arrival
        if arr.dtype == np.float64 and want.kind == "f":
            return arr.astype(want)
        if arr.dtype == np.float64 and want.kind == "u":
            info = np.iinfo(want)
            if arr.size and (np.any(arr != np.round(arr)) or arr.min() < info.min or arr.max() > info.max):
                raise unprocessable(
                    f"{field_}: nested list must hold integers in [{info.min}, {info.max}] for {want.name}"
                )
            return arr.astype(want)
        also = " (or float16)" if spec.name == "bev" else ""
        raise unprocessable(f"{field_}.dtype: expected {spec.dtype}{also}, got {arr.dtype.name}")

    @staticmethod
    def _batch_size(feeds: Arrays, history: np.ndarray | None) -> int:
        """The one batch size B of all inputs, and one anchor count A for anchors and scores."""
        arrays = {**feeds, **({"history": history} if history is not None else {})}
        sizes = {n: a.shape[0] for n, a in arrays.items()}
        batch = next(iter(sizes.values()))
        for name, b in sizes.items():
            if b != batch:
                raise unprocessable(f"inputs.{name}: batch {b} disagrees with {next(iter(sizes))}'s batch {batch}")
        if "scores" in feeds and feeds["scores"].shape[1] != feeds["anchors"].shape[1]:
            raise unprocessable(
                f"inputs.scores: {feeds['scores'].shape[1]} anchors, but inputs.anchors has {feeds['anchors'].shape[1]}"
            )
        return batch

    # -- batch, predict, unbatch (the batcher's inference thread) -------------------------------------
    def batch(self, jobs: list[Job], wide: bool = False) -> Arrays:
        """Complete the style of every job that sent history (one style call for them all), then stack along B."""
        groups: dict[tuple, list[Job]] = {}  # one style call per history length (equal keys may differ in it)
        for job in jobs:
            if job.history is not None:
                groups.setdefault(job.history.shape[1:], []).append(job)
        for waiting in groups.values():
            parts = [j.history for j in waiting if j.history is not None]
            history = parts[0] if len(parts) == 1 else np.concatenate(parts)
            style = self.engines[STYLE_GRAPH].run({"history": history}, ["style"], wide)["style"]
            for job, lo, hi in _rows(waiting):
                job.feeds["style"], job.history = style[lo:hi], None
        if len(jobs) == 1:
            return jobs[0].feeds
        return {n: np.concatenate([j.feeds[n] for j in jobs]) for n in jobs[0].feeds}

    def predict(self, graph: str, feeds: Arrays, jobs: list[Job], wide: bool = False) -> Arrays:
        """One engine call with the union of the jobs' outputs (and the metric's cost map); `wide`: on every core."""
        names = dict.fromkeys(o for j in jobs for o in j.params.outputs)
        if METRIC_OUTPUT in self.engines[graph].outputs:
            names[METRIC_OUTPUT] = None
        return self.engines[graph].run(feeds, list(names), wide)

    def unbatch(self, outputs: Arrays, jobs: list[Job]) -> list[Arrays]:
        """Split the batch's outputs back, one dict per job, checking that every job gets its own rows."""
        rows = _rows(jobs)
        answers = [{n: a[lo:hi] for n, a in outputs.items()} for _, lo, hi in rows]
        if len(answers) != len(jobs) or any(a.shape[0] != rows[-1][2] for a in outputs.values()):
            raise RuntimeError(f"{self.name}: unbatch made {len(answers)} answers for {len(jobs)} jobs")
        return answers

    def run(self, jobs: list[Job], wide: bool = False) -> list[Arrays]:
        """batch -> predict -> unbatch for a list of jobs sharing one key (`wide`: on the sessions with every core's
        threads, for a lone request)."""
        return self.unbatch(self.predict(jobs[0].graph, self.batch(jobs, wide), jobs, wide), jobs)

    # -- encode --------------------------------------------------------------------------------------
    @staticmethod
    def encode(arrays: Arrays, params: Params) -> Arrays:
        """The outputs the request asked for, float outputs in its output dtype."""
        want = np.dtype(params.output_dtype)
        return {n: cast(arrays[n], want) if arrays[n].dtype.kind == "f" else arrays[n] for n in params.outputs}

    def drawing(self, arrays: Arrays, outputs: Arrays) -> Drawing:
        """What render draws of sample 0 from the request's arrays and the graph's `render_outputs`."""
        raise NotImplementedError


class AnchorScoring(ServingAPI):
    """An anchor-score host (wote): reward-level fusion of every cost source, lambda per request."""

    fuses_rewards = True
    render_outputs = ("cost_map", "fused_scores", "best_anchor")

    def complete(self, feeds: Arrays, params: Params, batch: int) -> None:
        if "scores" not in feeds:  # no native scores: the cost alone ranks the anchors
            feeds["scores"] = np.zeros((batch, feeds["anchors"].shape[1]), np.float32)
        feeds[LAMBDA_INPUT] = np.full((batch,), params.lam, np.float32)

    def drawing(self, arrays: Arrays, outputs: Arrays) -> Drawing:
        """The anchors coloured by fused score; the native best only when the host's scores choose one."""
        given = arrays.get("scores")
        native = int(np.argmax(given[0])) if given is not None and np.ptp(given[0]) > 0 else None
        trajectories = arrays["anchors"][0, ..., :2]
        return Drawing(trajectories, outputs["fused_scores"][0], int(outputs["best_anchor"][0]), native)


class WaypointRegression(ServingAPI):
    """A regression host (resworld): the coupler's waypoints, no reward fusion."""

    render_outputs = ("cost_map", "waypoints")

    def drawing(self, arrays: Arrays, outputs: Arrays) -> Drawing:
        return Drawing(outputs["waypoints"][:1], None, 0, None)


KINDS: dict[str, type[ServingAPI]] = {"wote": AnchorScoring, "resworld": WaypointRegression}  # preset -> its kind


def serving_api(name: str, settings: Settings) -> ServingAPI:
    """The serving API of preset `name`."""
    return KINDS[name](name, settings)


def _rows(jobs: list[Job]) -> list[tuple[Job, int, int]]:
    """Each job with its rows [lo, hi) in the stacked batch."""
    out, lo = [], 0
    for job in jobs:
        out.append((job, lo, lo + job.samples))
        lo += job.samples
    return out
