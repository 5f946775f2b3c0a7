"""The tiny presets every service-side test runs on: configs, the exports' handle, settings, inputs; the repo root."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.config import PlanSConfig, ResWorldConfig, WoteConfig
from model.presets import PlanS
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
TINY = {
    "wote": WoteConfig(
        grid_h=16,
        grid_w=16,
        bev_channels=8,
        num_anchors=16,
        film_hidden=8,
        decoder_hidden=8,
        semantic_h=24,
        semantic_w=32,
    ),
    "resworld": ResWorldConfig(
        grid_h=20,
        grid_w=20,
        bev_channels=8,
        style_dim=4,
        query_dim=16,
        prior_grid=10,
        film_hidden=8,
        decoder_hidden=8,
        ffn_hidden=16,
        prior_heads=2,
        deform_heads=4,
        refine_layers=1,
    ),
}


@dataclass(frozen=True)
class Tiny:
    """The exported tiny presets: where they lie, their configs and the torch models they came from."""

    model_dir: Path
    configs: dict[str, PlanSConfig]
    models: dict[str, PlanS]


def make_settings(tiny: Tiny, **overrides: object) -> Settings:
    """Settings for the tiny presets on one CPU thread; overrides replace fields."""
    base = {"model_dir": tiny.model_dir, "providers": ["CPUExecutionProvider"], "threads": 1, "grpc_port": 0}
    return Settings(**{**base, **overrides})


def make_inputs(
    cfg: PlanSConfig, batch: int = 2, anchors: int | None = None, seed: int = 0, history: bool = False
) -> dict[str, np.ndarray]:
    """Random contract-shaped inputs for a tiny preset: style (or history), semantic and anchors for wote."""
    rng = np.random.default_rng(seed)
    f32 = np.float32
    bev = rng.normal(size=(batch, cfg.bev_channels, cfg.grid_h, cfg.grid_w))  # bev before ego: a seed keeps its inputs
    ego = np.stack([rng.uniform(0, 15, batch), rng.normal(0, 0.1, batch), rng.normal(0, 1, batch)], -1)
    out = {"bev": bev.astype(f32), "ego": ego.astype(f32)}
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
