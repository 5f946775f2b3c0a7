"""Driving-style codes: the kinematic score (wote), the GRU encoder (resworld), style dropout."""

from __future__ import annotations

import math

import torch
from torch import nn

from model.config import HISTORY_DIM, PlanSConfig

STYLE_ACCEL_SCALE = 2.0  # m/s^2 of rms acceleration that counts as fully aggressive
HISTORY_UNITS = (50.0, 5.0, 0.05, 30.0, 0.3)  # x, y (m), psi (rad), v (m/s), a (m/s^2): typical spans of u


def _rms(x: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(torch.mean(x * x, dim=-1))


def kinematic_style_score(history: torch.Tensor, dt: float = 0.5) -> torch.Tensor:
    """History (B, L, 5) of (x, y, psi, v, a) -> style (B, 2) = (s_lon, s_lat) in [0, 1]."""
    psi, v, a = history[..., 2], history[..., 3], history[..., 4]  # (B, L)
    dpsi = torch.remainder(psi[:, 1:] - psi[:, :-1] + math.pi, 2 * math.pi) - math.pi  # wrapped, (B, L-1)
    v_mid = 0.5 * (v[:, 1:] + v[:, :-1])  # speed at the finite difference's midpoint
    lat = v_mid * dpsi / dt  # lateral acceleration, (B, L-1)
    s_lon = torch.clamp(_rms(a) / STYLE_ACCEL_SCALE, 0.0, 1.0)
    s_lat = torch.clamp(_rms(lat) / STYLE_ACCEL_SCALE, 0.0, 1.0)
    return torch.stack([s_lon, s_lat], dim=-1)


class KinematicStyle(nn.Module):
    """The wote style encoder: a parameter-free kinematic score of the ego history."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.dt = cfg.dt

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return kinematic_style_score(history, self.dt)  # (B, 2)


class GRUStyleEncoder(nn.Module):
    """The resworld style encoder: s = GRU({u_t}) in R^{d_s}, the last hidden state."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.embed = nn.Linear(HISTORY_DIM, cfg.style_dim)
        with torch.no_grad():  # start with O(1) inputs: raw metres would saturate the tanh and drown heading and accel
            self.embed.weight /= torch.tensor(HISTORY_UNITS)
        self.gru = nn.GRU(input_size=cfg.style_dim, hidden_size=cfg.style_dim, batch_first=True)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        u = history - history[:, -1:, :] * history.new_tensor([1.0, 1.0, 1.0, 0.0, 0.0])  # poses relative to now
        _, h = self.gru(torch.tanh(self.embed(u)))  # (1, B, d_s)
        return h[0]  # (B, d_s)


def build_style_encoder(cfg: PlanSConfig) -> nn.Module:
    """The preset's history -> style encoder."""
    encoders = {"kinematic": KinematicStyle, "gru": GRUStyleEncoder}
    if cfg.style_encoder not in encoders:
        raise ValueError(f"unknown style_encoder {cfg.style_encoder!r}; expected one of {sorted(encoders)}")
    return encoders[cfg.style_encoder](cfg)


def style_dropout(style: torch.Tensor, neutral: torch.Tensor, p_drop: float, training: bool) -> torch.Tensor:
    """Replace each sample's style code with the neutral code with probability p_drop (training only)."""
    if not training or p_drop <= 0.0:
        return style
    drop = torch.rand(style.shape[0], 1, device=style.device) < p_drop  # (B, 1)
    return torch.where(drop, neutral.to(style).expand_as(style), style)
