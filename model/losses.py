"""Training losses: the contract's cost BCE and the two planning losses."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def cost_loss(cost_logits: torch.Tensor, cost_gt: torch.Tensor) -> torch.Tensor:
    """L_cost = sum_k BCEWithLogits(M_hat_k, M_gt_k), each averaged over cells (and the batch)."""
    per_cell = F.binary_cross_entropy_with_logits(cost_logits, cost_gt, reduction="none")  # (B, 4, H, W)
    return per_cell.mean(dim=(0, 2, 3)).sum()


def nearest_anchor(anchors: torch.Tensor, expert: torch.Tensor) -> torch.Tensor:
    """Index of the anchor closest to the expert in mean L2: anchors (B, A, T, 2+), expert (B, T, 2+) -> (B,)."""
    d = torch.linalg.vector_norm(anchors[..., :2] - expert[:, None, :, :2], dim=-1).mean(dim=-1)  # (B, A)
    return torch.argmin(d, dim=1)


def anchor_loss(fused_scores: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the fused scores (B, A) against the expert's nearest anchor (B,)."""
    return F.cross_entropy(fused_scores, target)


def waypoint_loss(waypoints: torch.Tensor, expert: torch.Tensor) -> torch.Tensor:
    """Mean L2 distance between predicted (B, T, 2) and expert (B, T, 2+) waypoints."""
    return torch.linalg.vector_norm(waypoints - expert[..., :2], dim=-1).mean()
