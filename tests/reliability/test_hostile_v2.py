"""V2 JSON as strict as v1, and V2 request parameters: what is refused, with which status and field."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.helpers.tiny import TINY, make_inputs, make_settings
from tests.helpers.wire import v2, v2_good

PREDICT = "/v1/models/wote/predict"


# -- V2 JSON as strict as v1; V2 parameters ----------------------------------------------------------------
V2_STRICT = [  # id, input name, its first value replaced by, status, text
    ("uint8-fraction", "semantic", 1.7, 422, "inputs.semantic.data"),
    ("uint8-out-of-range", "semantic", 300, 422, "inputs.semantic.data"),
    ("uint8-negative", "semantic", -1, 422, "inputs.semantic.data"),
    ("uint8-bool", "semantic", True, 422, "inputs.semantic.data"),
    ("fp32-number-as-string", "ego", "1e3", 422, "inputs.ego.data"),
    ("fp32-bool", "ego", True, 422, "inputs.ego.data"),
    ("fp32-null", "ego", None, 422, "inputs.ego.data"),
]


def strict_case(name: str, first: object) -> list[dict]:
    """The good V2 request with the first value of input `name` replaced by `first`."""
    specs = v2_good()
    for spec in specs:
        if spec["name"] == name:
            spec["data"] = [first] + spec["data"][1:]
    return specs


@pytest.mark.parametrize("name,first,status,text", [c[1:] for c in V2_STRICT], ids=[c[0] for c in V2_STRICT])
def test_v2_json_data_is_checked_as_strictly_as_v1(client, name, first, status, text):
    body, headers = v2(strict_case(name, first), parameters={"cost_source": "rule"})
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == status and text in r.json()["error"], r.text[:300]


def test_v1_nested_list_with_a_bool_is_refused_like_v2(client):
    inputs = {n: a.tolist() for n, a in make_inputs(TINY["wote"], batch=1).items()}
    inputs["ego"][0][0] = True  # numpy alone would make it 1.0
    r = client.post(PREDICT, json={"inputs": inputs})
    assert r.status_code == 422 and "inputs.ego" in r.json()["error"], r.text[:300]


V2_PARAMETERS = [  # id, request parameters, status, text
    ("unknown", {"lamda": 1.0}, 400, "parameters.lamda"),
    ("triton-prefixed-unknown", {"triton_anything": 1}, 400, "parameters.triton_anything"),
    ("sequence", {"sequence_id": 7, "sequence_start": True, "sequence_end": False}, 400, "parameters.sequence_id"),
    ("timeout-negative", {"timeout": -1}, 400, "parameters.timeout"),
    ("timeout-not-an-integer", {"timeout": "soon"}, 400, "parameters.timeout"),
    ("priority-not-an-integer", {"priority": 1.5}, 400, "parameters.priority"),
]


@pytest.mark.parametrize("parameters,status,text", [c[1:] for c in V2_PARAMETERS], ids=[c[0] for c in V2_PARAMETERS])
def test_v2_request_parameters_beyond_ours_and_tritons_are_refused(client, parameters, status, text):
    body, headers = v2(v2_good(), parameters=parameters)
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == status and text in r.json()["error"], r.text[:300]


def test_v2_standard_parameters_that_tritonclient_sends_are_accepted(client):
    body, headers = v2(v2_good(), parameters={"priority": 3, "timeout": 5_000_000, "binary_data_output": False})
    r = client.post("/v2/models/wote/infer", content=body, headers=headers)
    assert r.status_code == 200, r.text[:300]


def test_v2_timeout_is_the_requests_own_deadline(tiny):
    """With a 300 ms batching window, timeout=50 ms (in microseconds, as Triton's) is a 504; no timeout waits."""
    with TestClient(create_app(make_settings(tiny, models=["wote"], max_queue_delay_ms=300.0))) as c:
        body, headers = v2(v2_good(), parameters={"timeout": 50_000})
        start = time.perf_counter()
        r = c.post("/v2/models/wote/infer", content=body, headers=headers)
        waited = time.perf_counter() - start
        assert r.status_code == 504 and "timeout" in r.json()["error"], r.text[:300]
        assert waited < 0.3  # answered at its own deadline, not the window's end or request_timeout_s
        body, headers = v2(v2_good())
        assert c.post("/v2/models/wote/infer", content=body, headers=headers).status_code == 200
