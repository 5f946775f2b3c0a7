"""Settings parse the environment and refuse bad values; startup names a missing graph; render draws where it should."""
from __future__ import annotations

import io
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from pydantic import ValidationError

from export.manifest import IntegrityError, write_manifest
from service.app import create_app
from service.metrics import Window
from service.render import colormap, render_png, to_pixels
from service.settings import Settings


def test_environment_lists_and_numbers(monkeypatch):
    monkeypatch.setenv("PLANS_MODELS", "resworld")
    monkeypatch.setenv("PLANS_PROVIDERS", '["CPUExecutionProvider"]')
    monkeypatch.setenv("PLANS_MAX_BATCH_SIZE", "8")
    s = Settings()
    assert s.models == ["resworld"] and s.providers == ["CPUExecutionProvider"] and s.max_batch_size == 8


@pytest.mark.parametrize("field,value,text", [
    ("models", "wote,gpt", "PLANS_MODELS"),
    ("providers", "cuda", "PLANS_PROVIDERS"),
    ("optimization", "max", "PLANS_OPTIMIZATION"),
    ("max_batch_size", "0", "max_batch_size"),
    ("api_token", "short", "PLANS_API_TOKEN"),
])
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


CFG = {"x_min": 0.0, "x_max": 32.0, "y_min": -32.0, "y_max": 32.0, "grid_h": 8, "grid_w": 8}


def test_pixels_put_forward_up_and_left_left():
    px = to_pixels(np.array([[0.0, 0.0], [32.0, 32.0], [32.0, -32.0]]), CFG, scale=1.0)
    assert px.tolist() == [[4.0, 8.0], [0.0, 0.0], [8.0, 0.0]]  # ego at bottom centre; far-left at top-left


def test_render_puts_a_hot_cell_and_the_best_trajectory_where_they_belong():
    cost = np.zeros((4, 8, 8), np.float32)
    cost[0, 7, 0] = 1.0  # dynamic channel, farthest row (x max), first column (y min: rightmost)
    trajectories = np.array([[[4.0, 16.0], [28.0, 16.0]], [[4.0, -16.0], [28.0, -16.0]]])  # left and right lines
    png = render_png(cost, trajectories, np.array([0.0, 1.0]), best=1, cfg=CFG)
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    scale = img.shape[0] // 16  # 2x2 panels of 8 cells
    hot = img[scale // 2, 8 * scale - scale // 2]  # top-right cell of the dynamic panel
    assert hot.tolist() == colormap(np.array(1.0), "viridis").tolist()
    u_best = int(to_pixels(np.array([16.0, -16.0]), CFG, scale)[0])
    assert img[4 * scale, u_best].tolist() == [255, 255, 255]  # best line drawn white through x = 16 m
