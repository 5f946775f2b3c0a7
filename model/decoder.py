"""Four-channel semantic cost decoder: Dual AdaFiLM, then a light conv head to logits."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from model.config import EGO_DIM, NUM_CHANNELS, PlanSConfig
from model.film import DualAdaFiLM


class CostMap(NamedTuple):
    cost_logits: torch.Tensor  # (B, 4, H, W) pre-sigmoid M_hat
    cost_map: torch.Tensor  # (B, 4, H, W) M = sigmoid(M_hat)


class ConvHead(nn.Module):
    """1x1 reduce -> 3x3 context -> 1x1 to K logits."""

    def __init__(self, *, in_ch: int, hidden: int, out_ch: int, act: type[nn.Module] = nn.GELU) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, hidden, kernel_size=1),
            act(),
            nn.Conv2d(hidden, hidden, kernel_size=3, padding=1),
            act(),
            nn.Conv2d(hidden, out_ch, kernel_size=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class CostMapDecoder(nn.Module):
    """M_hat = Head(DualAdaFiLM(F; s, e)), M = sigmoid(M_hat). The ablations (cfg.use_film, cfg.use_style) act here,
    so training, evaluation and the exported graphs (whose inputs stay the same) all see them."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.use_style = cfg.use_style
        self.film = (
            DualAdaFiLM(channels=cfg.bev_channels, style_dim=cfg.style_dim, ego_dim=EGO_DIM, hidden=cfg.film_hidden)
            if cfg.use_film
            else None  # no AdaFiLM: the head reads the host features as they are; style and ego reach nothing
        )
        self.head = ConvHead(in_ch=cfg.bev_channels, hidden=cfg.decoder_hidden, out_ch=NUM_CHANNELS)
        self.register_buffer("ego_scale", torch.tensor(cfg.ego_scale), persistent=False)
        self.register_buffer("neutral_style", cfg.neutral_style.clone(), persistent=False)

    def forward(self, bev: torch.Tensor, style: torch.Tensor, ego: torch.Tensor) -> CostMap:
        if not self.use_style:  # the style branch always sees the neutral code, whatever the caller sends
            style = self.neutral_style.to(style).expand_as(style)
        f = bev if self.film is None else self.film(bev, style, ego / self.ego_scale)  # (B, C, H, W)
        logits = self.head(f)  # (B, 4, H, W)
        return CostMap(logits, torch.sigmoid(logits))
