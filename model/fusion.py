"""Reward-level fusion: sample cost logits along anchors, fuse with the native anchor score."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from model.config import CHANNEL_WEIGHTS, PlanSConfig, sample_map

LOG_EPS = 1e-6


def anchor_cost(cost_logits: torch.Tensor, anchors: torch.Tensor, cfg: PlanSConfig) -> torch.Tensor:
    """c_a = (1/T) sum_t sum_k w_k M_hat_k(anchor_a,t): logits (B, 4, H, W), anchors (B, A, T, 2|3) -> (B, A)."""
    samples = sample_map(cost_logits, anchors[..., :2], cfg)  # (B, 4, A, T)
    w = cost_logits.new_tensor(CHANNEL_WEIGHTS).view(1, -1, 1, 1)
    return (w * samples).sum(dim=1).mean(dim=-1)  # (B, A)


def fuse_rewards(
    scores: torch.Tensor, cost: torch.Tensor, lam: float | torch.Tensor = 1.0, eps: float = LOG_EPS
) -> torch.Tensor:
    """r_fused = r + lambda * max(log(1 - sigmoid(c)), log eps); lambda a float or a (B,) tensor."""
    lam = torch.as_tensor(lam, dtype=scores.dtype, device=scores.device)
    lam = lam.view(-1, 1) if lam.dim() == 1 else lam  # (B, 1) broadcasts over anchors
    penalty = torch.clamp(-F.softplus(cost), min=math.log(eps))  # log(1 - sigmoid(c)), clamped
    return scores + lam * penalty  # (B, A)
