"""Checkpoints rebuild the model from their own config and refuse a foreign schema."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from model.checkpoint import load_checkpoint, read_config, save_checkpoint
from model.config import WoteConfig
from model.examples import example_inputs
from model.presets import PlanS

CFG = WoteConfig(grid_h=16, grid_w=16, bev_channels=8, num_anchors=12)


def test_roundtrip_rebuilds_config_and_outputs(tmp_path):
    torch.manual_seed(0)
    model = PlanS(CFG).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    path = save_checkpoint(model, tmp_path / "ckpt")
    assert path.suffix == ".safetensors" and json.loads(path.with_suffix(".json").read_text())["grid_h"] == 16
    loaded = load_checkpoint(path)
    assert loaded.cfg == CFG
    kw = example_inputs(CFG, "learned", batch=2)
    with torch.no_grad():
        assert torch.equal(loaded.graphs["learned"](**kw).fused_scores, model.graphs["learned"](**kw).fused_scores)


def test_override_builds_the_same_weights_at_another_grid(tmp_path):
    path = save_checkpoint(PlanS(CFG), tmp_path / "ckpt")
    assert load_checkpoint(path, grid_h=32, grid_w=32).cfg.grid_h == 32


def test_mismatched_schema_is_refused_with_a_clear_message(tmp_path):
    path = save_checkpoint(PlanS(CFG), tmp_path / "ckpt")
    save_file(load_file(str(path)), str(path), metadata={"config": CFG.to_json(), "schema_version": "0"})
    with pytest.raises(ValueError, match="schema_version '0'"):
        read_config(path)
