"""The deployment tests run on the tiny exported presets of tests/conftest.py (one export, cached by source hash)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.tiny import Tiny


@pytest.fixture(scope="session")
def tiny_model_dir(tiny: Tiny) -> Path:
    """MODEL_DIR holding wote/ and resworld/ graphs of the tiny random-init presets."""
    return tiny.model_dir
