"""Settings parse the environment and refuse bad values; startup names a missing graph (render: test_render.py)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from model.manifest import IntegrityError, write_manifest
from service.app import create_app
from service.metrics import Window
from service.settings import Settings


def test_environment_lists_and_numbers(monkeypatch):
    monkeypatch.setenv("PLANS_MODELS", "resworld")
    monkeypatch.setenv("PLANS_PROVIDERS", '["CPUExecutionProvider"]')
    monkeypatch.setenv("PLANS_MAX_BATCH_SIZE", "8")
    s = Settings()
    assert s.models == ["resworld"] and s.providers == ["CPUExecutionProvider"] and s.max_batch_size == 8


@pytest.mark.parametrize(
    "field,value,text",
    [
        ("models", "wote,gpt", "PLANS_MODELS"),
        ("providers", "cuda", "PLANS_PROVIDERS"),
        ("optimization", "max", "PLANS_OPTIMIZATION"),
        ("max_batch_size", "0", "max_batch_size"),
        ("api_token", "short", "PLANS_API_TOKEN"),
    ],
)
def test_bad_settings_stop_with_a_message(monkeypatch, field, value, text):
    monkeypatch.setenv(f"PLANS_{field.upper()}", value)
    with pytest.raises(ValidationError, match=text):
        Settings()


def test_startup_names_the_missing_graph(tmp_path):
    app = create_app(Settings(model_dir=tmp_path, models=["wote"], providers=["CPUExecutionProvider"]))
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "wote" / "style.onnx")):
        with TestClient(app):
            pass


def test_startup_refuses_a_graph_altered_after_export(tiny, tmp_path):
    shutil.copytree(tiny.model_dir / "resworld", tmp_path / "resworld")
    write_manifest(tmp_path / "resworld", {"files": ["style.onnx", "coupler.onnx"]})
    with open(tmp_path / "resworld" / "coupler.onnx", "r+b") as f:  # flip one byte, keep the size
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 0xFF]))
    app = create_app(Settings(model_dir=tmp_path, models=["resworld"], providers=["CPUExecutionProvider"]))
    with pytest.raises(IntegrityError, match="coupler.onnx: sha256 differs"):
        with TestClient(app):
            pass


def test_window_percentiles_equal_numpy():
    w = Window(span_s=60.0)
    lat = np.random.default_rng(0).exponential(0.01, 500)
    w.requests.extend((__import__("time").monotonic(), x) for x in lat)
    s = w.summary("CPU")
    assert s["requests"] == 500
    assert s["p95_ms"] == pytest.approx(np.percentile(lat * 1e3, 95), abs=1e-3)
