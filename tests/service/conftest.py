"""Service fixtures: tiny exported presets (cached by source hash), their torch twins, apps and a real server."""
from __future__ import annotations

import hashlib
import shutil
import socket
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import msgpack
import numpy as np
import pytest
import torch
import uvicorn
from fastapi.testclient import TestClient

from model.config import PlanSConfig, ResWorldConfig, WoteConfig
from model.scorer import PlanS
from service import codec
from service.app import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
TINY = {
    "wote": WoteConfig(grid_h=16, grid_w=16, bev_channels=8, num_anchors=16, film_hidden=8, decoder_hidden=8, semantic_h=24, semantic_w=32),
    "resworld": ResWorldConfig(grid_h=20, grid_w=20, bev_channels=8, style_dim=4, query_dim=16, prior_grid=10, film_hidden=8,
                               decoder_hidden=8, ffn_hidden=16, prior_heads=2, deform_heads=4, refine_layers=1),
}
SEED = 0


@dataclass(frozen=True)
class Tiny:
    """The exported tiny presets: where they lie, their configs and the torch models they came from."""

    model_dir: Path
    configs: dict[str, PlanSConfig]
    models: dict[str, PlanS]


def source_key() -> str:
    """A hash of what an export depends on: the model/ and export/ modules loaded, the configs, torch's version."""
    import export.onnx_export  # noqa: F401  (loads every module the export uses)

    h = hashlib.sha256(torch.__version__.encode())
    files = {Path(m.__file__) for n, m in list(sys.modules.items()) if n.split(".")[0] in ("model", "export") and getattr(m, "__file__", None)}
    for path in sorted(files):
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


def make_settings(tiny: Tiny, **overrides: object) -> Settings:
    """Settings for the tiny presets on one CPU thread; overrides replace fields."""
    return Settings(**{"model_dir": tiny.model_dir, "providers": ["CPUExecutionProvider"], "threads": 1, **overrides})


@pytest.fixture(scope="session")
def client(tiny: Tiny) -> Iterator[TestClient]:
    """A TestClient over an app with default batching (engines loaded once for the session)."""
    with TestClient(create_app(make_settings(tiny))) as c:
        yield c


def free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


@contextmanager
def serve(settings: Settings, timeout_s: float = 60.0) -> Iterator[str]:
    """A real uvicorn server for `settings` on a free loopback port; yields its base URL."""
    sock = free_socket()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        if not server.started:
            raise RuntimeError("uvicorn did not start")
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()


@pytest.fixture(scope="session")
def server(tiny: Tiny) -> Iterator[str]:
    """A real server with a 20 ms batching window, so that concurrent requests share engine calls."""
    with serve(make_settings(tiny, max_queue_delay_ms=20.0, max_batch_size=16)) as url:
        yield url


def make_inputs(cfg: PlanSConfig, batch: int = 2, anchors: int | None = None, seed: int = 0, history: bool = False) -> dict[str, np.ndarray]:
    """Random contract-shaped inputs for a tiny preset: style (or history), semantic and anchors for wote."""
    rng = np.random.default_rng(seed)
    f32 = np.float32
    out = {"bev": rng.normal(size=(batch, cfg.bev_channels, cfg.grid_h, cfg.grid_w)).astype(f32),
           "ego": np.stack([rng.uniform(0, 15, batch), rng.normal(0, 0.1, batch), rng.normal(0, 1, batch)], -1).astype(f32)}
    if history:
        out["history"] = rng.normal(size=(batch, 6, 5)).astype(f32)
    else:
        out["style"] = rng.uniform(0, 1, size=(batch, cfg.style_dim)).astype(f32)
    if isinstance(cfg, WoteConfig):
        a = anchors or cfg.num_anchors
        t = np.arange(1, cfg.horizon + 1, dtype=f32) * cfg.dt
        x = t * rng.uniform(0, 12, size=(batch, a, 1))
        y = t**2 * rng.uniform(-1, 1, size=(batch, a, 1)) + rng.uniform(-8, 8, size=(batch, a, 1))
        out["anchors"] = np.stack([x, y], -1).astype(f32)
        out["scores"] = rng.normal(size=(batch, a)).astype(f32)
        out["semantic"] = rng.integers(0, 8, size=(batch, cfg.semantic_h, cfg.semantic_w), dtype=np.uint8)
    else:
        out["queries"] = rng.normal(size=(batch, cfg.horizon, cfg.query_dim)).astype(f32)
    return out


def torch_reference(model: PlanS, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The torch graph's outputs on numpy feeds: the independent reference for the served answers."""
    module = model.graphs[graph]
    names = getattr(module, "input_names")
    args = {n: torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in names}
    if graph in ("learned", "rule", "residual"):
        args = {"bev": None, "ego": None, "style": None, "semantic": None} | args
    with torch.no_grad():
        out = module(**args)
    return {k: v.numpy() for k, v in out._asdict().items()} if hasattr(out, "_asdict") else {"style": out.numpy()}


def msgpack_body(inputs: dict[str, np.ndarray], parameters: dict | None = None) -> bytes:
    """A v1 msgpack request body."""
    tensors = {n: codec.encode_tensor(a, codec.MSGPACK) for n, a in inputs.items()}
    return msgpack.packb({"inputs": tensors, "parameters": parameters or {}}, use_bin_type=True)


def post(client: TestClient, model: str, inputs: dict[str, np.ndarray], parameters: dict | None = None, route: str = "predict"):
    """POST a msgpack request with the TestClient."""
    return client.post(f"/v1/models/{model}/{route}", content=msgpack_body(inputs, parameters), headers={"Content-Type": codec.MSGPACK})


def outputs_of(response) -> dict[str, np.ndarray]:
    """The arrays of a successful v1 response (msgpack or JSON)."""
    assert response.status_code == 200, response.text
    body = msgpack.unpackb(response.content) if response.headers["content-type"] == codec.MSGPACK else response.json()
    return codec.decode_outputs(body["outputs"])
