"""A short synthetic training run: the losses fall, the checkpoint reloads, a coarse training grid ships full-grid
weights."""

import json

import torch

from model.checkpoint import load_checkpoint
from model.presets import PlanS, preset_for
from model.train import TrainConfig, train
from tests.model.world_fixtures import tiny_resworld, tiny_wote


def test_wote_training_lowers_the_cost_loss_and_reloads(tmp_path):
    cfg = tiny_wote()
    path = train(cfg, TrainConfig(steps=25, out=tmp_path, batch_size=4, lr=3e-3, seed=0))
    log = [json.loads(line) for line in (tmp_path / "wote_train_log.jsonl").read_text().splitlines()]
    assert len(log) == 25 and {"cost_learned", "plan_learned", "cost_residual", "plan_residual"} <= log[0].keys()
    # same held-out batch before and after training: the learned cost BCE falls
    preset = preset_for(cfg)
    batch = preset.world().batch((1, 0, 0), 4)[0]
    torch.manual_seed(0)
    before = preset.losses(PlanS(cfg).eval(), batch)["cost_learned"]
    after = preset.losses(load_checkpoint(path), batch)["cost_learned"]
    assert after < 0.8 * before


def test_resworld_trained_on_a_coarser_grid_saves_the_full_grid(tmp_path):
    cfg = tiny_resworld()
    path = train(cfg, TrainConfig(steps=2, out=tmp_path, batch_size=2, lr=1e-3, train_grid=(10, 10)))
    model = load_checkpoint(path)
    assert (model.cfg.grid_h, model.cfg.grid_w) == (cfg.grid_h, cfg.grid_w)
    batch = preset_for(cfg).world().batch((1, 0, 0), 2)[0]
    out = model.graphs["coupler"](batch["bev"], batch["ego"], model.graphs["style"](batch["history"]), batch["queries"])
    assert out.cost_map.shape == (2, 4, cfg.grid_h, cfg.grid_w) and out.waypoints.shape == (2, cfg.horizon, 2)
