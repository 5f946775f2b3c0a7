"""Fixtures of the reliability tests."""

from __future__ import annotations

import pytest

from service.serving import ServingAPI, serving_api
from tests.helpers.tiny import make_settings


@pytest.fixture(scope="module")
def apis(tiny) -> dict[str, ServingAPI]:
    """Both presets' decoders, loaded from the tiny exported graphs (batch limit 8)."""
    out = {}
    for name in ("wote", "resworld"):
        out[name] = serving_api(name, make_settings(tiny, max_batch_size=8))
        out[name].setup()
    return out
