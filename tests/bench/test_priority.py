"""plans-bench priority's requests: Triton's `priority` in the V2 header as tritonclient writes it, and nothing else
different between the probe's and the load's (the server's reading of it: tests/service/test_fastpath.py)."""

from __future__ import annotations

import json

import numpy as np

from bench import priority
from tests.helpers.tiny import TINY, make_inputs


def test_the_probe_and_the_load_differ_only_in_their_priority():
    feeds = make_inputs(TINY["wote"], batch=1) | {"lam": np.ones(1, np.float32)}
    first, second = priority.body(feeds, ["fused_scores"], 1), priority.body(feeds, ["fused_scores"], 2)
    length = int(first.header.partition(": ")[2])
    head = json.loads(first.data[:length])
    other = json.loads(second.data[: int(second.header.partition(": ")[2])])
    assert head["parameters"]["priority"] == 1 and other["parameters"]["priority"] == 2
    assert first.data[length:] == second.data[int(second.header.partition(": ")[2]) :]  # the same tensor bytes
    assert {k: v for k, v in head.items() if k != "parameters"} == {k: v for k, v in other.items() if k != "parameters"}
