"""The PLAN-S contract's names and numbers, in one torch-free module.

`/work/shared/CONTRACT.md` defines the tensors; this module is its code form. The model, the export, the
service and the benchmarks all read these names from here, so they cannot drift apart, and the service
(which must not import torch) can read them too: keep this module free of torch and numpy.
"""

from __future__ import annotations

import json

CONTRACT_VERSION = "1"

# -- cost-map channels ---------------------------------------------------------------------------------
CHANNELS = ("dynamic", "offroad", "static", "drivability")
CHANNEL_WEIGHTS = (1.0, 1.0, 1.0, -1.0)  # drivability is an inverse cost
NUM_CHANNELS = len(CHANNELS)
EGO_DIM = 3  # (speed m/s, yaw rate rad/s, longitudinal accel m/s^2)
HISTORY_DIM = 5  # (x, y, psi, v, a)

# -- presets and their graphs --------------------------------------------------------------------------
PRESET_NAMES = ("wote", "resworld")  # model names on the wire are the preset names
COST_SOURCES = ("learned", "rule", "residual")
DEFAULT_COST_SOURCE = "learned"
STYLE_GRAPH = "style"  # history -> style code, for both presets
COUPLER_GRAPH = "coupler"  # resworld's one graph: cost map, prior queries and waypoints
SOURCE_GRAPHS: dict[str, dict[str, str]] = {  # preset -> cost source -> the graph that serves it
    "wote": {source: source for source in COST_SOURCES},  # a scorer graph per source, named after it
    "resworld": {"learned": COUPLER_GRAPH},
}

# -- graph inputs and outputs --------------------------------------------------------------------------
INPUT_NAMES = ("bev", "ego", "style", "history", "anchors", "scores", "lam", "semantic", "queries")
LAMBDA_INPUT = "lam"  # the reward-fusion graphs' per-sample lambda: the `lambda` request parameter on the wire
OPTIONAL_INPUTS = ("style", "scores")  # style: from history; scores: zeros
STYLE_OUTPUTS = ("style",)
SCORER_OUTPUTS = ("cost_logits", "cost_map", "anchor_cost", "fused_scores", "best_anchor")
COUPLER_OUTPUTS = ("cost_logits", "cost_map", "prior_queries", "waypoints")
HIDDEN_BY_DEFAULT = ("cost_logits",)  # returned only when a request names it
METRIC_OUTPUT = "cost_map"  # always computed: the per-channel mean cost metric reads it

# -- the wire --------------------------------------------------------------------------------------------
WIRE_DTYPES = ("float32", "float16", "uint8", "int64")
OUTPUT_DTYPES = ("float32", "float16")
DEFAULT_OUTPUT_DTYPE = "float32"
PARAMETERS = ("lambda", "cost_source", "outputs", "output_dtype")  # request parameter names
DEFAULT_LAMBDA = 1.0
V2_HEADER = "Inference-Header-Content-Length"  # KServe V2 binary extension: JSON header length
MODEL_VERSION = "1"  # every model is served at this one version (V2 and gRPC metadata, statistics)

# -- dynamic dimensions ----------------------------------------------------------------------------------
BATCH_DIM = "batch"  # axis 0 of every input
DYNAMIC_AXES: dict[str, dict[int, str]] = {  # input -> {axis: dim name}, besides the batch
    "anchors": {1: "anchors"},
    "scores": {1: "anchors"},
    "history": {1: "history_len"},
    "semantic": {1: "semantic_h", 2: "semantic_w"},
}
DIM_RANGES: dict[str, tuple[int, int]] = {  # dim name -> (min, max): the export's default dynamic ranges
    "batch": (1, 4096),
    "anchors": (1, 8192),
    "history_len": (2, 256),
    "semantic_h": (2, 4096),
    "semantic_w": (2, 4096),
}
DIM_LABELS = {  # dim name -> words for error messages
    "batch": "batch size",
    "anchors": "anchors",
    "history_len": "history length",
    "semantic_h": "semantic rows",
    "semantic_w": "semantic columns",
}

# -- parity between PyTorch and ONNX Runtime (export/verify.py): worst relative error per file variant ------------
PARITY_TOLERANCE = {"fp32": 1e-4, "opt": 1e-4, "fp16": 1e-2}

# -- the contract inside each exported graph: ONNX metadata_props keys, JSON values ------------------------------
META_COST_SOURCES = "cost_sources"  # {cost source: graph} of the graph's preset
META_DIM_RANGES = "dim_ranges"  # {dim name: [min, max]}: the dynamic ranges the graph was exported with
META_CALIBRATION = "cost_calibration"  # {cost source: {scale, offset, default_lambda}} (model.calibration)


def dim_ranges_to_meta(ranges: dict[str, tuple[int, int]]) -> str:
    return json.dumps({name: [lo, hi] for name, (lo, hi) in ranges.items()}, sort_keys=True)


def dim_ranges_from_meta(metadata: dict[str, str]) -> dict[str, tuple[int, int]]:
    """A graph's exported dynamic ranges; the contract's defaults for dims (or whole graphs) that carry none."""
    stored = json.loads(metadata.get(META_DIM_RANGES, "{}"))
    return DIM_RANGES | {name: (int(lo), int(hi)) for name, (lo, hi) in stored.items()}


IDENTITY_CALIBRATION = {"scale": 1.0, "offset": 0.0, "default_lambda": DEFAULT_LAMBDA}  # a graph without one


def calibration_from_meta(metadata: dict[str, str], source: str) -> dict[str, float]:
    """`source`'s calibration {scale, offset, default_lambda} as a graph's metadata records it; the identity and the
    contract's lambda for a graph (or a field) that records none, which is what such a graph computes with."""
    stored = json.loads(metadata.get(META_CALIBRATION, "{}")).get(source, {})
    return {name: float(stored.get(name, default)) for name, default in IDENTITY_CALIBRATION.items()}


def default_lambda_from_meta(metadata: dict[str, str], source: str) -> float:
    """The fusion weight a graph's preset serves for `source` when a request names none: the validated one its
    metadata records, else the contract's default."""
    return calibration_from_meta(metadata, source)["default_lambda"]
