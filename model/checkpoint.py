"""Self-describing checkpoints: safetensors weights whose metadata holds the config, the schema and (wote) the
calibration of each cost source, plus the same as a JSON file beside them for people and tools.

Schema 2 adds the calibration (model.calibration); a schema-1 checkpoint loads with the identity calibration
and lambda = 1, which is what it was evaluated with."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors import safe_open
from safetensors.torch import load_file, save_file

from model.calibration import from_json, get_calibration, set_calibration, to_json
from model.config import PlanSConfig, config_from_dict
from model.presets import PlanS

SCHEMA_VERSION = "2"
READABLE_SCHEMAS = ("1", "2")
CALIBRATION_KEY = "calibration"


def save_checkpoint(model: PlanS, path: str | Path) -> Path:
    """Write `path` (.safetensors) and `path` with .json; returns the weights path."""
    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"config": model.cfg.to_json(), "schema_version": SCHEMA_VERSION}
    calibration = get_calibration(model)
    if calibration:
        meta[CALIBRATION_KEY] = to_json(calibration)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata=meta)
    described = {**json.loads(meta["config"]), "schema_version": SCHEMA_VERSION}
    if calibration:
        described[CALIBRATION_KEY] = json.loads(meta[CALIBRATION_KEY])
    path.with_suffix(".json").write_text(json.dumps(described, indent=2) + "\n")
    return path


def read_metadata(path: str | Path) -> dict[str, str]:
    """A checkpoint's metadata, after checking its schema version and that it holds a config."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    version = meta.get("schema_version")
    if version not in READABLE_SCHEMAS:
        raise ValueError(
            f"{path}: checkpoint schema_version {version!r}, this code reads {READABLE_SCHEMAS}; re-train or convert it"
        )
    if "config" not in meta:
        raise ValueError(f"{path}: checkpoint metadata has no 'config'")
    return meta


def read_config(path: str | Path) -> PlanSConfig:
    """The config stored in a checkpoint's metadata."""
    return config_from_dict(json.loads(read_metadata(path)["config"]))


def load_checkpoint(path: str | Path, **overrides) -> PlanS:
    """Rebuild the model from the checkpoint's own config (fields in `overrides` replaced), load its weights and
    its calibration (identity when it records none)."""
    meta = read_metadata(path)
    cfg = config_from_dict(json.loads(meta["config"]))
    if overrides:
        cfg = config_from_dict({**cfg.to_dict(), **overrides})
    model = PlanS(cfg)
    model.load_state_dict(load_file(str(path)), strict=True)
    if CALIBRATION_KEY in meta:
        set_calibration(model, from_json(meta[CALIBRATION_KEY]))
    return model.eval()
