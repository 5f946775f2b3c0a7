"""Rule cost: class masks of the host's semantic raster, resampled, smoothed, clipped to logits."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from model.config import PlanSConfig

# wote semantic ids: 0 background, 1 road, 2 walkway, 3 centerline, 4 static object, 5 vehicle, 6 pedestrian, 7 ego
NUM_CLASSES = 8
DYNAMIC_IDS = (5, 6)
STATIC_IDS = (4,)
ON_ROAD_IDS = (1, 3)  # offroad is everything else
DRIVABLE_IDS = (3,)
RULE_CLIP = 0.01


def class_masks(semantic: torch.Tensor) -> torch.Tensor:
    """Semantic ids (B, Hs, Ws) -> channel masks (B, 4, Hs, Ws) in {0, 1}: dynamic, offroad, static, drivability."""
    onehot = (
        semantic.long().unsqueeze(1) == torch.arange(NUM_CLASSES, device=semantic.device).view(1, -1, 1, 1)
    ).float()

    def any_of(ids: tuple[int, ...]) -> torch.Tensor:
        return onehot[:, list(ids)].sum(dim=1)  # (B, Hs, Ws)

    return torch.stack(
        [any_of(DYNAMIC_IDS), 1.0 - any_of(ON_ROAD_IDS), any_of(STATIC_IDS), any_of(DRIVABLE_IDS)], dim=1
    )


def gaussian_kernel(sigma: float) -> torch.Tensor:
    """Normalised 1-D Gaussian of radius ceil(3 sigma) cells."""
    radius = max(1, math.ceil(3.0 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gaussian_blur(masks: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian smoothing of (B, K, H, W), edges replicated so borders keep their value."""
    k = gaussian_kernel(sigma).to(masks)
    r, ch = k.numel() // 2, masks.shape[1]
    x = F.pad(masks, (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(ch, 1, 1, -1), groups=ch)  # along W
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(ch, 1, -1, 1), groups=ch)  # along H


def rule_cost_logits(semantic: torch.Tensor, cfg: PlanSConfig, sigma: float | None = None) -> torch.Tensor:
    """M_hat_rule = logit(clip(G_sigma * resample(mask_k), 0.01, 0.99)): (B, Hs, Ws) ids -> (B, 4, H, W)."""
    masks = class_masks(semantic)  # (B, 4, Hs, Ws)
    masks = F.interpolate(masks, size=(cfg.grid_h, cfg.grid_w), mode="bilinear", align_corners=False)
    smooth = gaussian_blur(masks, cfg.rule_sigma if sigma is None else sigma)  # (B, 4, H, W)
    return torch.logit(torch.clamp(smooth, RULE_CLIP, 1.0 - RULE_CLIP))
