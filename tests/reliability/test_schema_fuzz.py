"""Schemathesis against the service's own OpenAPI schema, over HTTP to a real server: every route, inputs that
fit the schema and inputs that do not. Zero 5xx; every refusal is JSON naming what was wrong; the server
then still answers a good request exactly. `make test` runs a few cases per route, `make fuzz` >= 500.
"""

from __future__ import annotations

import collections

import httpx
import msgpack
import numpy as np
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import codec
from service.app import create_app
from service.engine import Engine
from tests.helpers.reference import direct
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import msgpack_body

FAST, FULL = 3, 40  # examples per (route, generation mode, model path); FULL gives well over 500 cases
MODES = (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE)
MODELS = (None, "wote", "resworld")  # None: schemathesis picks the path's {model} too


@schemathesis.serializer("application/msgpack")
def _msgpack(ctx, value) -> bytes:
    return msgpack.packb(fits_msgpack(value), use_bin_type=True)


def fits_msgpack(value: object) -> object:
    """Integers past 64 bits (JSON has them, msgpack does not) as their decimal text."""
    if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**64:
        return str(value)
    if isinstance(value, list):
        return [fits_msgpack(v) for v in value]
    if isinstance(value, dict):
        return {k: fits_msgpack(v) for k, v in value.items()}
    return value


def strategies(schema, operation) -> st.SearchStrategy:
    """Positive and negative cases of one operation, with {model} free or fixed to a served preset."""
    fixed = [None] if "{model}" not in operation.path else MODELS
    return st.one_of(
        [operation.as_strategy(mode, path_parameters={"model": m} if m else None) for mode in MODES for m in fixed]
    )


def fuzz_operation(url: str, session: requests.Session, schema, operation, n: int, sent: collections.Counter) -> None:
    """Send `n` generated cases of one operation; count them in `sent` under its route."""

    @settings(max_examples=n, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(strategies(schema, operation))
    def check(case) -> None:
        response = case.call(base_url=url, session=session, timeout=30)
        sent[operation.label] += 1
        assert response.status_code < 500, f"{response.status_code} {response.text[:300]}\n{case.as_curl_command()}"
        if response.status_code >= 400:
            error = response.json()["error"]
            assert isinstance(error, str) and ":" in error, error  # "field: what was wrong"

    check()


def fuzz_routes(url: str, schema, examples: int) -> collections.Counter:
    """Run `examples` cases per strategy of every operation; the count of cases sent per route."""
    sent: collections.Counter = collections.Counter()
    session = requests.Session()
    for result in schema.get_all_operations():
        operation = result.ok()
        n = examples * (len(MODES) * (len(MODELS) if "{model}" in operation.path else 1))
        fuzz_operation(url, session, schema, operation, n, sent)
    return sent


def still_exact(url: str, tiny) -> None:
    """A good request after the fuzzing: the same answer as ONNX Runtime on its own."""
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=77)
    r = httpx.post(
        f"{url}/v1/models/wote/predict",
        content=msgpack_body(inputs),
        headers={"Content-Type": codec.MSGPACK},
        timeout=30,
    )
    assert r.status_code == 200, r.text
    got = codec.decode_outputs(msgpack.unpackb(r.content)["outputs"])
    engines = {g: Engine(tiny.model_dir / "wote" / f"{g}.onnx", warmup=False) for g in ("style", "learned")}
    np.testing.assert_allclose(got["fused_scores"], direct(engines, inputs, "learned", 1.0)["fused_scores"], atol=1e-5)


@pytest.mark.parametrize(
    "examples,least", [pytest.param(FAST, 50, id="fast"), pytest.param(FULL, 500, id="full", marks=pytest.mark.slow)]
)
def test_every_route_answers_generated_requests_without_a_5xx(server, tiny, examples, least):
    schema = schemathesis.openapi.from_dict(create_app(make_settings(tiny)).openapi())
    sent = fuzz_routes(server, schema, examples)
    routes = {r.ok().label for r in schema.get_all_operations()}
    print(
        f"\nschemathesis: {sum(sent.values())} cases over {len(sent)} routes: "
        + ", ".join(f"{k} {v}" for k, v in sorted(sent.items()))
    )
    assert set(sent) == routes and sum(sent.values()) >= least
    still_exact(server, tiny)
