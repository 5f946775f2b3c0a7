"""The graphs the service runs, one module each: the wote scorers (learned, rule, residual), the resworld
coupler and the style graph. Each `forward` takes exactly the graph's ONNX inputs, in their exported order."""

from __future__ import annotations

import inspect
from typing import ClassVar, NamedTuple

import torch
from torch import nn

from model.config import PlanSConfig, ResWorldConfig, WoteConfig
from model.contract import COST_SOURCES, DEFAULT_LAMBDA
from model.coupling import RefinementPlanner
from model.decoder import CostMapDecoder
from model.fusion import anchor_cost, fuse_rewards
from model.rule import rule_cost_logits
from model.style import build_style_encoder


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


class Graph(nn.Module):
    """A module exported as one ONNX graph: `input_names` is read off `forward`, so the two cannot disagree."""

    input_names: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        cls.input_names = tuple(inspect.signature(cls.forward).parameters)[1:]  # drop self


class LearnedCost(nn.Module):
    """M_hat from the style-conditioned decoder."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.decoder = CostMapDecoder(cfg)

    def forward(self, bev: torch.Tensor, ego: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        return self.decoder(bev, style, ego).cost_logits  # (B, 4, H, W)


class RuleCost(nn.Module):
    """M_hat_rule from the host's semantic raster; nothing learned."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def forward(self, semantic: torch.Tensor) -> torch.Tensor:
        return rule_cost_logits(semantic, self.cfg)  # (B, 4, H, W)


class ResidualCost(nn.Module):
    """M_hat_rule plus a learned correction from the decoder."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.decoder = CostMapDecoder(cfg)

    def forward(
        self, bev: torch.Tensor, ego: torch.Tensor, style: torch.Tensor, semantic: torch.Tensor
    ) -> torch.Tensor:
        return rule_cost_logits(semantic, self.cfg) + self.decoder(bev, style, ego).cost_logits  # (B, 4, H, W)


class AnchorScorer(Graph):
    """Reward-level fusion: cost map -> per-anchor cost c -> r_fused = r + lambda log(1 - sigmoid(c)).
    Subclasses pick the cost source; the submodule is named `cost` in every one (checkpoint keys)."""

    def __init__(self, cfg: WoteConfig, cost: nn.Module) -> None:
        super().__init__()
        self.cfg, self.cost = cfg, cost
        # the source's calibration c -> scale c + offset (model.calibration): fitted after training, stored in
        # the checkpoint's metadata rather than its weights, and constants of the exported graph
        self.register_buffer("cost_scale", torch.ones(()), persistent=False)
        self.register_buffer("cost_offset", torch.zeros(()), persistent=False)
        self.default_lambda = DEFAULT_LAMBDA  # served when a request names none; not used by forward

    def score(
        self, logits: torch.Tensor, anchors: torch.Tensor, scores: torch.Tensor, lam: torch.Tensor
    ) -> ScorerOutput:
        """logits (B, 4, H, W), anchors (B, A, T, 2|3), scores (B, A), lam (B,) -> the scorer's outputs."""
        c = self.cost_scale * anchor_cost(logits, anchors, self.cfg) + self.cost_offset  # (B, A), calibrated
        fused = fuse_rewards(scores, c, lam)  # (B, A)
        return ScorerOutput(logits, torch.sigmoid(logits), c, fused, torch.argmax(fused, dim=1))


class LearnedScorer(AnchorScorer):
    def __init__(self, cfg: WoteConfig) -> None:
        super().__init__(cfg, LearnedCost(cfg))

    def forward(
        self,
        bev: torch.Tensor,  # (B, C, H, W)
        ego: torch.Tensor,  # (B, 3)
        style: torch.Tensor,  # (B, d_s)
        anchors: torch.Tensor,  # (B, A, T, 2|3)
        scores: torch.Tensor,  # (B, A)
        lam: torch.Tensor,  # (B,)
    ) -> ScorerOutput:
        return self.score(self.cost(bev, ego, style), anchors, scores, lam)


class RuleScorer(AnchorScorer):
    def __init__(self, cfg: WoteConfig) -> None:
        super().__init__(cfg, RuleCost(cfg))

    def forward(
        self,
        semantic: torch.Tensor,  # (B, Hs, Ws) uint8
        anchors: torch.Tensor,  # (B, A, T, 2|3)
        scores: torch.Tensor,  # (B, A)
        lam: torch.Tensor,  # (B,)
    ) -> ScorerOutput:
        return self.score(self.cost(semantic), anchors, scores, lam)


class ResidualScorer(AnchorScorer):
    def __init__(self, cfg: WoteConfig) -> None:
        super().__init__(cfg, ResidualCost(cfg))

    def forward(
        self,
        bev: torch.Tensor,  # (B, C, H, W)
        ego: torch.Tensor,  # (B, 3)
        style: torch.Tensor,  # (B, d_s)
        semantic: torch.Tensor,  # (B, Hs, Ws) uint8
        anchors: torch.Tensor,  # (B, A, T, 2|3)
        scores: torch.Tensor,  # (B, A)
        lam: torch.Tensor,  # (B,)
    ) -> ScorerOutput:
        return self.score(self.cost(bev, ego, style, semantic), anchors, scores, lam)


SCORERS: dict[str, type[AnchorScorer]] = dict(
    zip(COST_SOURCES, (LearnedScorer, RuleScorer, ResidualScorer), strict=True)
)


def build_scorer(cfg: WoteConfig, source: str) -> AnchorScorer:
    """The scorer graph of one cost source."""
    if source not in SCORERS:
        raise ValueError(f"unknown cost source {source!r}; expected one of {COST_SOURCES}")
    return SCORERS[source](cfg)


class RegressionCoupler(Graph):
    """Attention-level fusion: cost map -> prior queries Q' -> gated refinement -> waypoints."""

    def __init__(self, cfg: ResWorldConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.decoder = CostMapDecoder(cfg)
        self.planner = RefinementPlanner(cfg)

    def forward(
        self, bev: torch.Tensor, ego: torch.Tensor, style: torch.Tensor, queries: torch.Tensor
    ) -> CouplerOutput:
        logits, cost_map = self.decoder(bev, style, ego)  # (B, 4, H, W) each
        prior, waypoints = self.planner(bev, logits, cost_map, queries, ego)  # (B, T, d), (B, T, 2)
        return CouplerOutput(logits, cost_map, prior, waypoints)


class StyleGraph(Graph):
    """history (B, L, 5) -> style (B, d_s): the graph the service runs when a request sends no style."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.encoder = build_style_encoder(cfg)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return self.encoder(history)
