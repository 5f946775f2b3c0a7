"""The preset classes: which one a config gets, the graphs and shard arrays each declares, the anchor builder."""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
import torch

from model.anchors import build_anchors
from model.config import PlanSConfig
from model.data import COMMON_KEYS, shard_keys
from model.presets import PlanS, ResWorldPreset, WotePreset, preset_for
from model.world import sample_world
from tests.model.world_fixtures import tiny_resworld, tiny_wote


@dataclass(frozen=True)
class OtherConfig(PlanSConfig):
    preset: ClassVar[str] = "other"


def test_each_config_gets_its_preset_and_an_unknown_one_is_named():
    assert type(preset_for(tiny_wote())) is WotePreset and type(preset_for(tiny_resworld())) is ResWorldPreset
    with pytest.raises(ValueError, match="'other'.*OtherConfig"):
        PlanS(OtherConfig())


@pytest.mark.parametrize(
    "make_cfg, graphs, plan_keys",
    [
        (tiny_wote, ("style", "learned", "rule", "residual"), ("anchors", "scores")),
        (tiny_resworld, ("style", "coupler"), ("queries",)),
    ],
    ids=["wote", "resworld"],
)
def test_graphs_and_shard_arrays_match_the_contract(make_cfg, graphs, plan_keys):
    """Reference: the contract's graph names per preset and docs/world.md's shard table."""
    cfg = make_cfg()
    assert PlanS(cfg).graph_names == graphs
    assert shard_keys(cfg) == COMMON_KEYS + plan_keys
    batch = preset_for(cfg).world().batch((0, 0, 0), 2)[0]
    assert "cost_mask" in batch  # the style-free target's binary masks: what the evaluation measures, not trained on
    assert tuple(k for k in batch if k != "cost_mask") == shard_keys(cfg)


def test_history_length_comes_from_the_preset():
    wote, resworld = tiny_wote(), tiny_resworld(history_len=5)
    assert preset_for(wote).world().batch((0, 0, 0), 1)[0]["history"].shape == (1, 8, 5)
    assert preset_for(resworld).world().batch((0, 0, 0), 1)[0]["history"].shape == (1, 5, 5)


def test_anchor_builder_clusters_the_worlds_expert_plans():
    """Reference: the experts of the same scenes drawn straight from the world; every anchor is one of
    their cluster means, so it lies within the experts' range, and the vocabulary is sorted by final x."""
    cfg = tiny_wote(num_anchors=3)
    experts = np.stack([sample_world(np.random.default_rng([7, i]), cfg, 8).expert for i in range(30)])
    anchors = build_anchors(cfg, n=30, iters=5).numpy()
    assert anchors.shape == (3, cfg.horizon, 2)
    assert np.all(np.diff(anchors[:, -1, 0]) >= 0)
    assert np.all(anchors >= experts.min(axis=0) - 1e-5) and np.all(anchors <= experts.max(axis=0) + 1e-5)
    torch.testing.assert_close(torch.from_numpy(anchors), build_anchors(cfg, n=30, iters=5))  # seeded
