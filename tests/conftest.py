"""Fixtures shared by every test package: the tiny presets exported once, an in-process app and a real server."""

from __future__ import annotations

import hashlib
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient

from model.presets import PlanS
from service.app import create_app
from tests.helpers.net import serve
from tests.helpers.tiny import TINY, Tiny, make_settings

SEED = 0


def source_key() -> str:
    """A hash of what an export depends on: the model/ and export/ modules loaded, the configs, torch's version."""
    import export.onnx_export  # noqa: F401  (loads every module the export uses)

    h = hashlib.sha256(torch.__version__.encode())
    loaded = [m for n, m in list(sys.modules.items()) if n.split(".")[0] in ("model", "export")]
    for path in sorted({Path(m.__file__) for m in loaded if getattr(m, "__file__", None)}):
        h.update(path.name.encode() + path.read_bytes())
    for cfg in TINY.values():
        h.update(cfg.to_json().encode())
    return h.hexdigest()[:16]


def tiny_models() -> dict[str, PlanS]:
    torch.manual_seed(SEED)
    return {name: PlanS(cfg).eval() for name, cfg in TINY.items()}


@pytest.fixture(scope="session")
def tiny(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Tiny:
    """Export the tiny presets once per source version (kept in pytest's cache: the export takes ~40 s)."""
    from export.onnx_export import export_preset

    models = tiny_models()
    store = getattr(request.config, "cache", None)  # absent under -p no:cacheprovider
    cache = store.mkdir("plans-tiny-models") if store else tmp_path_factory.mktemp("plans-tiny-models")
    target = cache / source_key()
    if not target.is_dir():
        from export.cli import quiet

        staging = cache / f"staging-{time.time_ns()}"
        try:
            with quiet():
                for model in models.values():
                    export_preset(model, staging)
            staging.rename(target)
        except OSError:
            if not target.is_dir():  # not just another session exporting the same version first
                raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return Tiny(target, dict(TINY), models)


@pytest.fixture(scope="session")
def client(tiny: Tiny) -> Iterator[TestClient]:
    """A TestClient over an app with default batching (engines loaded once for the session)."""
    with TestClient(create_app(make_settings(tiny))) as c:
        yield c


@pytest.fixture(scope="session")
def server(tiny: Tiny) -> Iterator[str]:
    """A real server with a 20 ms batching window, so that concurrent requests share engine calls."""
    with serve(make_settings(tiny, max_queue_delay_ms=20.0, max_batch_size=16)) as url:
        yield url
