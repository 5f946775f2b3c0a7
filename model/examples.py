"""Example inputs of the PLAN-S graphs: random, contract-shaped ones for smoke runs, export and tests
(`example_inputs`), and realistic ones, the request of a held-out synthetic scene in the service's v1 wire
format (`scene_arrays`, `request_body`: what `plans example` writes)."""

from __future__ import annotations

import base64
import json
from typing import Any

import msgpack
import numpy as np
import torch

from model.config import PlanSConfig
from model.contract import DEFAULT_COST_SOURCE, INPUT_NAMES, SOURCE_GRAPHS, STYLE_GRAPH
from model.presets import PlanS, call_graph, preset_for
from model.world import EVAL_SPLIT

MSGPACK, JSON = "application/msgpack", "application/json"  # the v1 media types
NOT_SENT = ("lam", "style")  # lam travels as the `lambda` parameter; the server derives style from the history
MAP_OUTPUTS = ("cost_logits", "cost_map")  # left out of a written answer: /render draws them
# a scene request's parameters: the cost source spelt out, lambda left to the served model's (calibrated) default
REQUEST_PARAMETERS = {"cost_source": DEFAULT_COST_SOURCE}


def example_inputs(
    cfg: PlanSConfig, graph: str, batch: int = 2, anchors: int | None = None, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Keyword inputs for `PlanS(cfg).graphs[graph]` at batch `batch` (and `anchors` anchors for scorers)."""
    return preset_for(cfg).example_inputs(graph, batch=batch, anchors=anchors, seed=seed)


def request_inputs(cfg: PlanSConfig) -> tuple[str, ...]:
    """The inputs a scene request sends: every one a graph of the preset takes, in the contract's order."""
    taken = {name for graph in preset_for(cfg).graph_types.values() for name in graph.input_names}
    return tuple(name for name in INPUT_NAMES if name in taken and name not in NOT_SENT)


def scene_arrays(cfg: PlanSConfig, scene: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The request inputs (batch 1) of held-out scene `scene`: the scene of that index that
    `plans-eval --seed SEED --batch-size 1` evaluates, never one seen in training."""
    batch, _ = preset_for(cfg).world().batch((EVAL_SPLIT, seed, scene), 1)
    return {name: batch[name].numpy() for name in request_inputs(cfg)}


def as_sent(arrays: dict[str, np.ndarray], bev_dtype: str) -> dict[str, np.ndarray]:
    """The arrays as the wire carries them: `bev` in `bev_dtype` (float16 halves the request), the rest as they are."""
    return {name: a.astype(bev_dtype) if name == "bev" else a for name, a in arrays.items()}


def request_body(arrays: dict[str, np.ndarray], parameters: dict[str, Any], fmt: str) -> bytes:
    """A v1 predict body, `{"inputs": {name: {dtype, shape, data}}, "parameters"}`, in msgpack or JSON (`fmt`):
    the wire format docs/api.md defines (little-endian, C order; bytes in msgpack, base64 text in JSON)."""
    inputs = {}
    for name, a in arrays.items():
        data = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes()
        inputs[name] = {
            "dtype": a.dtype.name,
            "shape": list(a.shape),
            "data": data if fmt == MSGPACK else base64.b64encode(data).decode("ascii"),
        }
    body = {"inputs": inputs, "parameters": parameters}
    return (
        msgpack.packb(body, use_bin_type=True) if fmt == MSGPACK else json.dumps(body, separators=(",", ":")).encode()
    )


@torch.no_grad()
def answer(model: PlanS, arrays: dict[str, np.ndarray], parameters: dict[str, Any]) -> dict[str, list]:
    """The torch graphs' answer to a request, as the server computes it (float16 widened, style from history,
    the scorer's default lambda unless the request names one), every output but the cost maps, as lists."""
    inputs = {
        name: torch.from_numpy(a.astype(np.float32) if a.dtype.kind == "f" else a.copy()) for name, a in arrays.items()
    }
    inputs["style"] = model.graphs[STYLE_GRAPH](inputs["history"])
    graph = model.graphs[SOURCE_GRAPHS[model.cfg.name][parameters.get("cost_source", DEFAULT_COST_SOURCE)]]
    if "lam" in graph.input_names:  # a scorer: it holds its calibrated default lambda
        lam = parameters.get("lambda", graph.default_lambda)
        inputs["lam"] = torch.full((inputs["bev"].shape[0],), float(lam))
    out = call_graph(graph, inputs)._asdict()
    return {name: np.round(value.numpy(), 5).tolist() for name, value in out.items() if name not in MAP_OUTPUTS}
