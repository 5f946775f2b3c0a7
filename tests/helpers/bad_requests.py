"""The v1 table of malformed requests: test_bad_input sends each one; test_malformed checks that its own
table repeats none.

Each case: id, model, body, headers, the status it must get, and text its message must contain.
"""

from __future__ import annotations

import json

import msgpack
import numpy as np

from service import codec
from tests.helpers.tiny import TINY, make_inputs
from tests.helpers.wire import JSN, MSG, good, mp, tensor, wire


def nan_at(name: str, value: float) -> np.ndarray:
    """A good input with one element set to `value`."""
    arr = good(name).copy()
    arr.flat[3] = value
    return arr


CASES = [  # id, model, body, headers, status, text the message must contain
    ("not-msgpack", "wote", b"\xc1\xc1\xc1", MSG, 400, "body"),
    ("not-json", "wote", b"{inputs:", JSN, 400, "body"),
    ("body-not-a-map", "wote", msgpack.packb([1, 2]), MSG, 400, "body"),
    ("unknown-top-level-key", "wote", mp(extra=1), MSG, 400, "body.extra"),
    ("no-inputs", "wote", msgpack.packb({"parameters": {}}), MSG, 400, "inputs"),
    ("missing-input", "wote", mp(wire(ego=None)), MSG, 400, "inputs.ego"),
    (
        "missing-semantic-for-rule",
        "wote",
        mp(wire(semantic=None), {"cost_source": "rule"}),
        MSG,
        400,
        "inputs.semantic",
    ),
    ("no-style-no-history", "wote", mp(wire(style=None)), MSG, 400, "inputs.style"),
    ("unknown-input", "wote", mp(wire(foo=good("ego"))), MSG, 400, "inputs.foo"),
    ("wrong-dtype", "wote", mp(wire(ego=good("ego").astype(np.int64))), MSG, 422, "inputs.ego.dtype"),
    ("unsupported-dtype", "wote", mp(wire(ego=tensor("complex64", [2, 3], b"\0" * 48))), MSG, 422, "inputs.ego.dtype"),
    ("float16-not-bev", "wote", mp(wire(ego=good("ego").astype(np.float16))), MSG, 422, "inputs.ego.dtype"),
    ("shape-vs-preset", "wote", mp(wire(bev=np.zeros((2, 7, 16, 16), np.float32))), MSG, 422, "inputs.bev"),
    ("rank-vs-preset", "wote", mp(wire(ego=np.zeros((2, 3, 1), np.float32))), MSG, 422, "inputs.ego"),
    ("batch-mismatch", "wote", mp(wire(ego=np.zeros((3, 3), np.float32))), MSG, 422, "inputs.ego"),
    ("anchor-count-mismatch", "wote", mp(wire(scores=np.zeros((2, 5), np.float32))), MSG, 422, "inputs.scores"),
    ("data-length", "wote", mp(wire(ego=tensor("float32", [2, 3], b"\0" * 20))), MSG, 400, "inputs.ego.data"),
    ("tensor-map-incomplete", "wote", mp(wire(ego={"dtype": "float32", "shape": [2, 3]})), MSG, 400, "inputs.ego"),
    ("negative-dim", "wote", mp(wire(ego=tensor("float32", [2, -3], b""))), MSG, 400, "inputs.ego.shape"),
    (
        "huge-declared-shape",
        "wote",
        mp(wire(bev=tensor("float32", [1 << 20, 1 << 20, 1 << 20, 8], b"\0"))),
        MSG,
        413,
        "inputs.bev.shape",
    ),
    ("nan", "wote", mp(wire(ego=nan_at("ego", np.nan))), MSG, 422, "inputs.ego"),
    ("inf", "wote", mp(wire(bev=nan_at("bev", np.inf))), MSG, 422, "inputs.bev"),
    (
        "empty-batch",
        "wote",
        mp({n: codec.encode_tensor(a[:0], codec.MSGPACK) for n, a in make_inputs(TINY["wote"]).items()}),
        MSG,
        422,
        "empty batch",
    ),
    (
        "batch-over-max",
        "wote",
        mp(
            {
                n: codec.encode_tensor(np.repeat(a[:1], 33, 0), codec.MSGPACK)
                for n, a in make_inputs(TINY["wote"]).items()
            }
        ),
        MSG,
        422,
        "max_batch_size",
    ),
    (
        "history-too-short",
        "wote",
        mp(wire(style=None, history=np.zeros((2, 1, 5), np.float32))),
        MSG,
        422,
        "inputs.history",
    ),
    ("unknown-model", "nope", mp(), MSG, 404, "model"),
    ("unknown-cost-source", "wote", mp(parameters={"cost_source": "magic"}), MSG, 400, "parameters.cost_source"),
    ("resworld-rule", "resworld", mp(wire("resworld"), {"cost_source": "rule"}), MSG, 400, "parameters.cost_source"),
    ("resworld-lambda", "resworld", mp(wire("resworld"), {"lambda": 0.5}), MSG, 400, "parameters.lambda"),
    ("unknown-parameter", "wote", mp(parameters={"lamda": 1.0}), MSG, 400, "parameters.lamda"),
    ("bad-lambda", "wote", mp(parameters={"lambda": "x"}), MSG, 400, "parameters.lambda"),
    ("unknown-output", "wote", mp(parameters={"outputs": ["waypoints"]}), MSG, 400, "parameters.outputs"),
    ("bad-output-dtype", "wote", mp(parameters={"output_dtype": "float64"}), MSG, 400, "parameters.output_dtype"),
    ("content-type", "wote", mp(), {"Content-Type": "text/plain"}, 415, "Content-Type"),
    ("no-content-type", "wote", mp(), {}, 415, "Content-Type"),
    (
        "bad-base64",
        "wote",
        json.dumps({"inputs": {"ego": {"dtype": "float32", "shape": [2, 3], "data": "@@@"}}}).encode(),
        JSN,
        400,
        "inputs.ego.data",
    ),
    ("ragged-list", "wote", json.dumps({"inputs": {"ego": [[1, 2, 3], [1, 2]]}}).encode(), JSN, 422, "inputs.ego"),
    ("list-of-strings", "wote", json.dumps({"inputs": {"ego": [["a", "b", "c"]]}}).encode(), JSN, 422, "inputs.ego"),
    (
        "semantic-list-out-of-range",
        "wote",
        json.dumps(
            {
                "inputs": {
                    **{n: a.tolist() for n, a in make_inputs(TINY["wote"]).items()},
                    "semantic": np.full((2, 24, 32), 300).tolist(),
                },
                "parameters": {"cost_source": "rule"},
            }
        ).encode(),
        JSN,
        422,
        "inputs.semantic",
    ),
]
