"""Every graph at batch 1 and 3: the contract's shapes and dtypes and inputs; gradients reach every parameter."""

import dataclasses
import inspect

import pytest
import torch

from model.config import ResWorldConfig, WoteConfig
from model.examples import example_inputs
from model.fusion import anchor_cost, fuse_rewards
from model.graphs import build_scorer
from model.presets import PlanS

WOTE = WoteConfig(grid_h=16, grid_w=16, bev_channels=8, num_anchors=12, semantic_h=32, semantic_w=16)
RESWORLD = ResWorldConfig(
    grid_h=20,
    grid_w=20,
    bev_channels=8,
    query_dim=16,
    prior_grid=10,
    prior_heads=2,
    deform_heads=4,
    deform_points=2,
    refine_layers=2,
    ffn_hidden=32,
)


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("source", ["learned", "rule", "residual"])
def test_anchor_scorer_shapes(batch, source):
    out = PlanS(WOTE).graphs[source](**example_inputs(WOTE, source, batch=batch, anchors=5))
    assert out.cost_logits.shape == out.cost_map.shape == (batch, 4, 16, 16)
    assert out.anchor_cost.shape == out.fused_scores.shape == (batch, 5)
    assert out.best_anchor.shape == (batch,) and out.best_anchor.dtype == torch.int64
    assert torch.equal(out.best_anchor, out.fused_scores.argmax(dim=1))
    assert torch.allclose(out.cost_map, torch.sigmoid(out.cost_logits))


def test_anchor_scorer_composes_the_fusion_functions():
    kw = example_inputs(WOTE, "learned", batch=2, anchors=6)
    kw["lam"] = torch.tensor([0.5, 2.0])
    out = build_scorer(WOTE, "learned")(**kw)
    assert torch.allclose(out.anchor_cost, anchor_cost(out.cost_logits, kw["anchors"], WOTE))
    assert torch.allclose(out.fused_scores, fuse_rewards(kw["scores"], out.anchor_cost, kw["lam"]))


@pytest.mark.parametrize("batch", [1, 3])
def test_regression_coupler_and_style_shapes(batch):
    model = PlanS(RESWORLD)
    out = model.graphs["coupler"](**example_inputs(RESWORLD, "coupler", batch=batch))
    assert out.cost_logits.shape == out.cost_map.shape == (batch, 4, 20, 20)
    assert out.prior_queries.shape == (batch, RESWORLD.horizon, RESWORLD.query_dim)
    assert out.waypoints.shape == (batch, RESWORLD.horizon, 2)
    assert model.graphs["style"](**example_inputs(RESWORLD, "style", batch=batch)).shape == (batch, 64)
    assert PlanS(WOTE).graphs["style"](**example_inputs(WOTE, "style", batch=batch)).shape == (batch, 2)


def test_unknown_cost_source_is_refused():
    with pytest.raises(ValueError, match="unknown cost source"):
        build_scorer(WOTE, "oracle")


@pytest.mark.parametrize("cfg", [WOTE, RESWORLD], ids=["wote", "resworld"])
def test_gradients_reach_every_trainable_parameter(cfg):
    """Perturb the identity start (its zero last FiLM layers block first-layer gradients on step one by design)."""
    torch.manual_seed(0)
    model = PlanS(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    loss = 0.0
    for name, graph in model.graphs.items():
        if name == "style":
            continue
        kw = example_inputs(cfg, name, batch=2, anchors=4)
        if name == "coupler":
            kw["style"] = model.graphs["style"](example_inputs(cfg, "style", batch=2)["history"])
            out = graph(**kw)
            loss = loss + out.cost_logits.mean() + out.waypoints.pow(2).mean()
        else:
            loss = loss + graph(**kw).fused_scores.logsumexp(dim=1).mean()
    loss.backward()
    silent = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().max() == 0]
    assert silent == []


def test_ablation_switches_remove_the_interfaces():
    plain = PlanS(dataclasses.replace(RESWORLD, use_prior=False, use_gate=False))
    names = [n for n, _ in plain.named_parameters()]
    assert not any(".prior." in n or "gate_logit" in n for n in names)
    full = [n for n, _ in PlanS(RESWORLD).named_parameters()]
    assert any(".prior." in n for n in full) and any("gate_logit" in n for n in full)


@pytest.mark.parametrize(
    "cfg, graphs",
    [
        (
            WOTE,
            {
                "style": ("history",),
                "learned": ("bev", "ego", "style", "anchors", "scores", "lam"),
                "rule": ("semantic", "anchors", "scores", "lam"),
                "residual": ("bev", "ego", "style", "semantic", "anchors", "scores", "lam"),
            },
        ),
        (RESWORLD, {"style": ("history",), "coupler": ("bev", "ego", "style", "queries")}),
    ],
    ids=["wote", "resworld"],
)
def test_each_forward_takes_exactly_the_onnx_inputs_the_service_feeds(cfg, graphs):
    """The reference: the input names and order of the graphs exported before the per-preset split."""
    model = PlanS(cfg)
    assert {name: graph.input_names for name, graph in model.graphs.items()} == graphs
    for name, graph in model.graphs.items():
        assert tuple(inspect.signature(graph.forward).parameters) == graphs[name]
        assert tuple(example_inputs(cfg, name, batch=1, anchors=3)) == graphs[name]


def test_residual_scorer_is_the_rule_plus_the_learned_logits():
    """Independent reference: the rule and learned scorers' logits, the learned one given the residual's decoder."""
    torch.manual_seed(0)
    model = PlanS(WOTE)
    with torch.no_grad():
        for p in model.graphs["residual"].parameters():
            p.add_(torch.randn_like(p) * 0.1)
    model.graphs["learned"].cost.decoder.load_state_dict(model.graphs["residual"].cost.decoder.state_dict())
    kw = example_inputs(WOTE, "residual", batch=2, anchors=4)
    with torch.no_grad():
        residual = model.graphs["residual"](**kw).cost_logits
        rule = model.graphs["rule"](kw["semantic"], kw["anchors"], kw["scores"], kw["lam"]).cost_logits
        learned = model.graphs["learned"](kw["bev"], kw["ego"], kw["style"], kw["anchors"], kw["scores"], kw["lam"])
    learned = learned.cost_logits
    torch.testing.assert_close(residual, rule + learned)
