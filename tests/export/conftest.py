"""Export fixtures: tiny random-init checkpoints of both presets, exported once per session by `plans-export`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from export.cli import main
from model.checkpoint import load_checkpoint
from model.presets import PlanS
from tests.helpers.checkpoints import SMALL, write_checkpoint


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


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    root = tmp_path_factory.mktemp("export")
    ckpts = {p: write_checkpoint(p, root / "weights" / f"{p}.safetensors", seed=i) for i, p in enumerate(SMALL)}
    main(
        [
            "--weights-dir",
            str(root / "weights"),
            "--out",
            str(root / "onnx"),
            "--fp16",
            "--triton-repo",
            str(root / "triton"),
        ]
    )
    return Exported(root / "onnx", root / "triton", ckpts)
