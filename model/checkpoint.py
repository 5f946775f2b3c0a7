"""Self-describing checkpoints: safetensors weights whose metadata holds the config and schema,
plus the same config as a JSON file beside them for people and tools."""
from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file, save_file
from safetensors import safe_open

from model.config import PlanSConfig, config_from_dict
from model.scorer import PlanS

SCHEMA_VERSION = "1"


def save_checkpoint(model: PlanS, path: str | Path) -> Path:
    """Write `path` (.safetensors) and `path` with .json; returns the weights path."""
    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"config": model.cfg.to_json(), "schema_version": SCHEMA_VERSION}
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata=meta)
    path.with_suffix(".json").write_text(json.dumps({**json.loads(meta["config"]), "schema_version": SCHEMA_VERSION}, indent=2) + "\n")
    return path


def read_config(path: str | Path) -> PlanSConfig:
    """The config stored in a checkpoint's metadata, after checking its schema version."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ValueError(f"{path}: checkpoint schema_version {version!r}, this code reads {SCHEMA_VERSION!r}; re-train or convert it")
    if "config" not in meta:
        raise ValueError(f"{path}: checkpoint metadata has no 'config'")
    return config_from_dict(json.loads(meta["config"]))


def load_checkpoint(path: str | Path, **overrides) -> PlanS:
    """Rebuild the model from the checkpoint's own config (fields in `overrides` replaced) and load its weights."""
    cfg = read_config(path)
    if overrides:
        cfg = config_from_dict({**cfg.to_dict(), **overrides})
    model = PlanS(cfg)
    model.load_state_dict(load_file(str(path)), strict=True)
    return model.eval()
