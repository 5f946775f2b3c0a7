"""The models a benchmark runs: PLAN-S presets of the contract's full shapes (or tiny ones for smoke
runs), with the shipped weights when `weights/` has them and seeded random ones otherwise (latency
does not depend on the weights' values), exported once to ONNX and cached by content."""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from export.onnx_export import export_preset
from export.variants import to_fp16
from model.checkpoint import load_checkpoint
from model.config import PRESETS, PlanSConfig, config_from_dict
from model.examples import example_inputs
from model.presets import PlanS

MAIN_GRAPH = {"wote": "learned", "resworld": "coupler"}  # the graph a request runs when it sends a style
CACHE = Path("runs/bench/models")
WEIGHTS = Path("weights")
SEED = 0
TINY = {  # every size small, every code path kept: for smoke runs in seconds
    "wote": {
        "bev_channels": 8,
        "grid_h": 16,
        "grid_w": 16,
        "num_anchors": 16,
        "film_hidden": 8,
        "decoder_hidden": 8,
        "semantic_h": 16,
        "semantic_w": 32,
    },
    "resworld": {
        "bev_channels": 16,
        "grid_h": 20,
        "grid_w": 20,
        "prior_grid": 10,
        "query_dim": 32,
        "ffn_hidden": 32,
        "style_dim": 8,
        "film_hidden": 8,
        "decoder_hidden": 8,
    },
}


@dataclass(frozen=True)
class BenchModel:
    """One preset ready to benchmark: the torch model, its ONNX files and where they came from."""

    cfg: PlanSConfig
    model: PlanS
    root: Path  # models directory the service loads: root/<preset>/<graph>.onnx
    weights: str  # "shipped <sha256[:12]>" or "random-init seed 0"

    @property
    def graph(self) -> str:
        return MAIN_GRAPH[self.cfg.name]

    @property
    def onnx_path(self) -> Path:
        return self.root / self.cfg.name / f"{self.graph}.onnx"


def bench_config(preset: str, tiny: bool = False) -> PlanSConfig:
    """The preset's default (contract) config, or its tiny smoke-run variant."""
    cfg = PRESETS[preset]()
    return config_from_dict({**cfg.to_dict(), **TINY[preset]}) if tiny else cfg


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build_model(cfg: PlanSConfig) -> tuple[PlanS, str, str]:
    """(model, weights description, weights sha256): shipped weights of this exact config, else seeded random init."""
    path = WEIGHTS / f"{cfg.name}.safetensors"
    if path.exists():
        model = load_checkpoint(path)
        if model.cfg == cfg:
            sha = _sha256(path)
            return model, f"shipped {path} ({sha[:12]})", sha
    torch.manual_seed(SEED)
    return PlanS(cfg).eval(), f"random-init seed {SEED}", ""


def prepare(preset: str, tiny: bool = False, cache: Path = CACHE) -> BenchModel:
    """Build the preset and export it to ONNX under cache/<key>/ unless that export already exists."""
    cfg = bench_config(preset, tiny)
    model, weights, sha = build_model(cfg)
    exporter = Path(sys.modules[export_preset.__module__].__file__).read_bytes()  # a changed exporter re-exports
    key = hashlib.sha256(
        f"{cfg.to_json()}|{sha}|{torch.__version__}|{onnx.__version__}".encode() + exporter
    ).hexdigest()[:16]
    root = Path(cache) / key
    if not root.exists():  # export beside it, then rename: a killed run never leaves half a model directory
        tmp = root.with_name(f"{key}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        export_preset(model, tmp, checkpoint_sha256=sha)
        try:
            tmp.rename(root)
        except OSError:  # another process exported the same key first
            shutil.rmtree(tmp, ignore_errors=True)
    return BenchModel(cfg, model, root, weights)


def torch_inputs(bm: BenchModel, batch: int, seed: int = SEED) -> dict[str, torch.Tensor | None]:
    """Contract-shaped keyword inputs of the main graph at `batch`."""
    return example_inputs(bm.cfg, bm.graph, batch=batch, seed=seed)


def feeds(bm: BenchModel, batch: int, seed: int = SEED) -> dict[str, np.ndarray]:
    """The same inputs as numpy ONNX feeds (absent optional inputs dropped)."""
    return {k: v.numpy() for k, v in torch_inputs(bm, batch, seed).items() if v is not None}


def fp16_path(bm: BenchModel) -> Path:
    """The main graph's fp16 variant `<graph>.fp16.onnx` (fp32 on the wire), made by the exporter's own converter."""
    out = bm.onnx_path.with_suffix(".fp16.onnx")
    if not out.exists():
        to_fp16(bm.onnx_path, out)
    return out
