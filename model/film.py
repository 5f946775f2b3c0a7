"""Dual AdaFiLM: style modulates channels [0, C/2), ego state modulates [C/2, C)."""

from __future__ import annotations

import torch
from torch import nn


class AffineMLP(nn.Module):
    """Two-layer MLP: condition (B, D) -> per-channel (gamma, beta), each (B, N, 1, 1); starts at (1, 0)."""

    def __init__(self, *, in_dim: int, hidden: int, channels: int, act: type[nn.Module] = nn.SiLU) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), act(), nn.Linear(hidden, 2 * channels))
        nn.init.zeros_(self.net[-1].weight)  # identity at initialisation keeps the host features intact
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d_gamma, beta = self.net(cond).chunk(2, dim=-1)  # (B, N) each
        return (1.0 + d_gamma)[..., None, None], beta[..., None, None]


class DualAdaFiLM(nn.Module):
    """F~_c = gamma_c(s) F_c + beta_c(s) for c < C/2, gamma_c(e) F_c + beta_c(e) otherwise."""

    def __init__(self, *, channels: int, style_dim: int, ego_dim: int, hidden: int) -> None:
        super().__init__()
        if channels % 2:
            raise ValueError(f"DualAdaFiLM needs an even channel count, got {channels}")
        self.half = channels // 2
        self.style_mlp = AffineMLP(in_dim=style_dim, hidden=hidden, channels=self.half)
        self.ego_mlp = AffineMLP(in_dim=ego_dim, hidden=hidden, channels=channels - self.half)

    def forward(self, bev: torch.Tensor, style: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        f_s, f_e = bev[:, : self.half], bev[:, self.half :]  # (B, C/2, H, W) each
        g_s, b_s = self.style_mlp(style)
        g_e, b_e = self.ego_mlp(ego)
        return torch.cat([g_s * f_s + b_s, g_e * f_e + b_e], dim=1)  # (B, C, H, W)
