"""Reliability fixtures: the service tests' tiny presets, apps and real servers, reused as they are."""
from __future__ import annotations

from tests.service.conftest import client, server, tiny  # noqa: F401  (the same session fixtures)
