"""The deployment tests run on the service tests' tiny exported presets (one export, cached by source hash)."""
from __future__ import annotations

import socket
from pathlib import Path

import pytest

from tests.service.conftest import Tiny, client, make_inputs, tiny  # noqa: F401  (fixtures and helpers reused)


@pytest.fixture(scope="session")
def tiny_model_dir(tiny: Tiny) -> Path:  # noqa: F811
    """MODEL_DIR holding wote/ and resworld/ graphs of the tiny random-init presets."""
    return tiny.model_dir


def free_port() -> int:
    """A loopback TCP port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
