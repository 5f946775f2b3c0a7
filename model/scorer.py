"""The graphs the service runs: AnchorScorer (wote), RegressionCoupler (resworld), and the
per-preset container PlanS that training, checkpoints and export share."""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from model.config import PlanSConfig, ResWorldConfig, WoteConfig
from model.coupling import RefinementPlanner
from model.decoder import CostMapDecoder
from model.fusion import anchor_cost, fuse_rewards
from model.rule import rule_cost_logits
from model.style import build_style_encoder

COST_SOURCES = ("learned", "rule", "residual")


class ScorerOutput(NamedTuple):
    cost_logits: torch.Tensor  # (B, 4, H, W)
    cost_map: torch.Tensor  # (B, 4, H, W)
    anchor_cost: torch.Tensor  # (B, A)
    fused_scores: torch.Tensor  # (B, A)
    best_anchor: torch.Tensor  # (B,) int64


class CouplerOutput(NamedTuple):
    cost_logits: torch.Tensor  # (B, 4, H, W)
    cost_map: torch.Tensor  # (B, 4, H, W)
    prior_queries: torch.Tensor  # (B, T, d)
    waypoints: torch.Tensor  # (B, T, 2)


class LearnedCost(nn.Module):
    """M_hat from the style-conditioned decoder."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.decoder = CostMapDecoder(cfg)

    def forward(self, bev, ego, style, semantic) -> torch.Tensor:
        return self.decoder(bev, style, ego).cost_logits


class RuleCost(nn.Module):
    """M_hat_rule from the host's semantic raster; nothing learned."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def forward(self, bev, ego, style, semantic) -> torch.Tensor:
        return rule_cost_logits(semantic, self.cfg)


class ResidualCost(nn.Module):
    """M_hat_rule plus a learned correction from the decoder."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.decoder = CostMapDecoder(cfg)

    def forward(self, bev, ego, style, semantic) -> torch.Tensor:
        return rule_cost_logits(semantic, self.cfg) + self.decoder(bev, style, ego).cost_logits


COST_MODULES: dict[str, type[nn.Module]] = {"learned": LearnedCost, "rule": RuleCost, "residual": ResidualCost}
COST_INPUTS: dict[str, tuple[str, ...]] = {
    "learned": ("bev", "ego", "style"),
    "rule": ("semantic",),
    "residual": ("bev", "ego", "style", "semantic"),
}


class AnchorScorer(nn.Module):
    """Reward-level fusion: cost map -> per-anchor cost c -> r_fused = r + lambda log(1 - sigmoid(c))."""

    def __init__(self, cfg: WoteConfig, source: str = "learned") -> None:
        super().__init__()
        if source not in COST_MODULES:
            raise ValueError(f"unknown cost source {source!r}; expected one of {COST_SOURCES}")
        self.cfg, self.source = cfg, source
        self.cost = COST_MODULES[source](cfg)

    @property
    def input_names(self) -> tuple[str, ...]:
        return COST_INPUTS[self.source] + ("anchors", "scores", "lam")

    def forward(
        self,
        bev: torch.Tensor | None,  # (B, C, H, W)
        ego: torch.Tensor | None,  # (B, 3)
        style: torch.Tensor | None,  # (B, d_s)
        anchors: torch.Tensor,  # (B, A, T, 2|3)
        scores: torch.Tensor,  # (B, A)
        lam: torch.Tensor,  # (B,)
        semantic: torch.Tensor | None = None,  # (B, Hs, Ws) uint8
    ) -> ScorerOutput:
        logits = self.cost(bev, ego, style, semantic)  # (B, 4, H, W)
        c = anchor_cost(logits, anchors, self.cfg)  # (B, A)
        fused = fuse_rewards(scores, c, lam)  # (B, A)
        return ScorerOutput(logits, torch.sigmoid(logits), c, fused, torch.argmax(fused, dim=1))


class RegressionCoupler(nn.Module):
    """Attention-level fusion: cost map -> prior queries Q' -> gated refinement -> waypoints."""

    input_names = ("bev", "ego", "style", "queries")

    def __init__(self, cfg: ResWorldConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.decoder = CostMapDecoder(cfg)
        self.planner = RefinementPlanner(cfg)

    def forward(self, bev: torch.Tensor, ego: torch.Tensor, style: torch.Tensor, queries: torch.Tensor) -> CouplerOutput:
        logits, cost_map = self.decoder(bev, style, ego)  # (B, 4, H, W) each
        prior, waypoints = self.planner(bev, logits, cost_map, queries, ego)  # (B, T, d), (B, T, 2)
        return CouplerOutput(logits, cost_map, prior, waypoints)


class StyleGraph(nn.Module):
    """history (B, L, 5) -> style (B, d_s): the graph the service runs when a request sends no style."""

    input_names = ("history",)

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.encoder = build_style_encoder(cfg)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return self.encoder(history)


class PlanS(nn.Module):
    """Every trainable PLAN-S piece of one preset, by graph name: what a checkpoint holds."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.cfg = cfg
        graphs: dict[str, nn.Module] = {"style": StyleGraph(cfg)}
        if isinstance(cfg, WoteConfig):
            graphs |= {source: AnchorScorer(cfg, source) for source in COST_SOURCES}
        elif isinstance(cfg, ResWorldConfig):
            graphs["coupler"] = RegressionCoupler(cfg)
        else:
            raise TypeError(f"no PLAN-S graphs for config {type(cfg).__name__}")
        self.graphs = nn.ModuleDict(graphs)

    @property
    def graph_names(self) -> tuple[str, ...]:
        return tuple(self.graphs.keys())
