"""Export fixtures: tiny random-init checkpoints of both presets, exported once per session by `plans-export`."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from export.cli import main
from model.checkpoint import load_checkpoint, save_checkpoint
from model.config import ResWorldConfig, WoteConfig
from model.scorer import PlanS

SMALL = {
    "wote": WoteConfig(grid_h=16, grid_w=16, bev_channels=8, film_hidden=16, decoder_hidden=8, semantic_h=32, semantic_w=48),
    "resworld": ResWorldConfig(grid_h=20, grid_w=20, bev_channels=16, style_dim=16, query_dim=32, prior_grid=10, film_hidden=16,
                               decoder_hidden=8, ffn_hidden=64, prior_heads=4, deform_heads=4, refine_layers=1),
}


@dataclass(frozen=True)
class Exported:
    """One `plans-export --fp16 --triton-repo` run over both presets."""

    out: Path
    triton: Path
    checkpoints: dict[str, Path]

    def preset_dir(self, preset: str) -> Path:
        return self.out / preset

    def model(self, preset: str) -> PlanS:
        """The torch model rebuilt from its checkpoint: the parity reference."""
        return load_checkpoint(self.checkpoints[preset])


def write_checkpoint(preset: str, path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    return save_checkpoint(PlanS(SMALL[preset]), path)


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    root = tmp_path_factory.mktemp("export")
    ckpts = {p: write_checkpoint(p, root / "weights" / f"{p}.safetensors", seed=i) for i, p in enumerate(SMALL)}
    main(["--weights-dir", str(root / "weights"), "--out", str(root / "onnx"), "--fp16", "--triton-repo", str(root / "triton")])
    return Exported(root / "onnx", root / "triton", ckpts)
