"""Random, contract-shaped example inputs for each graph: for smoke runs, export and tests."""
from __future__ import annotations

import torch

from model.config import HISTORY_DIM, PlanSConfig
from model.rule import NUM_CLASSES
from model.scorer import COST_INPUTS


def example_inputs(cfg: PlanSConfig, graph: str, batch: int = 2, anchors: int | None = None, seed: int = 0) -> dict[str, torch.Tensor]:
    """Keyword inputs for `PlanS(cfg).graphs[graph]` at batch `batch` (and `anchors` anchors for scorers)."""
    g = torch.Generator().manual_seed(seed)
    a = anchors or getattr(cfg, "num_anchors", 0)
    t = torch.arange(1, cfg.horizon + 1, dtype=torch.float32) * cfg.dt
    x = t * torch.empty(batch, a, 1).uniform_(0.0, 12.0, generator=g)  # forward progress at 0-12 m/s
    y = t**2 * torch.empty(batch, a, 1).uniform_(-1.0, 1.0, generator=g)  # gentle curvature
    full = {
        "bev": torch.randn(batch, cfg.bev_channels, cfg.grid_h, cfg.grid_w, generator=g),
        "ego": torch.stack([torch.rand(batch, generator=g) * 15, torch.randn(batch, generator=g) * 0.1, torch.randn(batch, generator=g)], -1),
        "style": torch.rand(batch, cfg.style_dim, generator=g),
        "history": torch.randn(batch, 8, HISTORY_DIM, generator=g),
        "anchors": torch.stack([x, y], dim=-1),
        "scores": torch.randn(batch, a, generator=g),
        "lam": torch.ones(batch),
        "semantic": torch.randint(0, NUM_CLASSES, (batch, getattr(cfg, "semantic_h", cfg.grid_h), getattr(cfg, "semantic_w", cfg.grid_w)), generator=g).to(torch.uint8),
        "queries": torch.randn(batch, cfg.horizon, getattr(cfg, "query_dim", 1), generator=g),
    }
    if graph == "style":
        names = ("history",)
    elif graph == "coupler":
        names = ("bev", "ego", "style", "queries")
    else:
        return {"bev": None, "ego": None, "style": None, "semantic": None} | {k: full[k] for k in COST_INPUTS[graph] + ("anchors", "scores", "lam")}
    return {k: full[k] for k in names}
