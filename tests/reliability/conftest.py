"""Fixtures of the reliability tests."""

from __future__ import annotations

import pytest

from service.model_api import ModelAPI
from tests.helpers.tiny import make_settings


@pytest.fixture(scope="module")
def apis(tiny) -> dict[str, ModelAPI]:
    """Both presets' decoders, loaded from the tiny exported graphs (batch limit 8)."""
    out = {}
    for name in ("wote", "resworld"):
        out[name] = ModelAPI(name, make_settings(tiny, max_batch_size=8))
        out[name].setup()
    return out
