"""Small random-init checkpoints of both presets, the export tests' inputs."""

from __future__ import annotations

from pathlib import Path

import torch

from model.checkpoint import save_checkpoint
from model.config import ResWorldConfig, WoteConfig
from model.presets import PlanS

SMALL = {
    "wote": WoteConfig(
        grid_h=16, grid_w=16, bev_channels=8, film_hidden=16, decoder_hidden=8, semantic_h=32, semantic_w=48
    ),
    "resworld": ResWorldConfig(
        grid_h=20,
        grid_w=20,
        bev_channels=16,
        style_dim=16,
        query_dim=32,
        prior_grid=10,
        film_hidden=16,
        decoder_hidden=8,
        ffn_hidden=64,
        prior_heads=4,
        deform_heads=4,
        refine_layers=1,
    ),
}


def write_checkpoint(preset: str, path: Path, seed: int) -> Path:
    """A safetensors checkpoint of `preset` at SMALL size, initialised from `seed`."""
    torch.manual_seed(seed)
    return save_checkpoint(PlanS(SMALL[preset]), path)
