"""The frozen stand-in host: a fixed, seeded random linear map of a noisy multi-scale blur of the one-hot semantic
raster (and the host's predicted future occupancy) into C channels, and the host's planning inputs: the
regression host's waypoint queries, the anchor host's vocabulary and native scores.
Nothing here is trained; its weights depend only on the seed and the sizes, not on the grid resolution."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from model.config import PlanSConfig, WoteConfig
from model.rule import NUM_CLASSES, gaussian_kernel
from model.world.raster import OCCUPANCY_TIMES

HOST_SEED = 1234
BLUR_M = (0.0, 1.0, 2.5, 5.0)  # metres: the host's receptive fields
BEV_NOISE = 0.1
QUERY_NOISE = 0.1
QUERY_FREQS = 8
INPUT_CHANNELS = NUM_CLASSES + len(OCCUPANCY_TIMES)
SCORE_TEMP = 4.0  # m of mean distance to the host's plan per unit of log-score
SCORE_NOISE = 0.2
ANCHOR_FILE = Path(__file__).resolve().parent.parent / "data" / "wote_anchors.npy"  # built by model.anchors


def blur_metric(x: torch.Tensor, sigma_m: float, cell_x: float, cell_y: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, K, H, W) with a standard deviation of sigma_m metres on both axes."""
    if sigma_m <= 0.0:
        return x
    ch = x.shape[1]
    k_y, k_x = gaussian_kernel(sigma_m / cell_y).to(x), gaussian_kernel(sigma_m / cell_x).to(x)
    r_y, r_x = k_y.numel() // 2, k_x.numel() // 2
    x = F.conv2d(
        F.pad(x, (r_y, r_y, 0, 0), mode="replicate"), k_y.view(1, 1, 1, -1).expand(ch, 1, 1, -1), groups=ch
    )  # along W
    x = F.conv2d(
        F.pad(x, (0, 0, r_x, r_x), mode="replicate"), k_x.view(1, 1, -1, 1).expand(ch, 1, -1, 1), groups=ch
    )  # along H
    return x


class HostEncoder:
    """bev = P @ ([blur_s(onehot(semantic), occupancy) for s in BLUR_M] + noise), with P a fixed seeded (C, F)
    matrix."""

    def __init__(self, cfg: PlanSConfig, seed: int = HOST_SEED) -> None:
        self.cfg = cfg
        g = torch.Generator().manual_seed(seed)
        n_feat = INPUT_CHANNELS * len(BLUR_M)
        self.proj = torch.randn(cfg.bev_channels, n_feat, generator=g) / math.sqrt(n_feat)  # (C, F)

    @torch.no_grad()
    def __call__(self, semantic: torch.Tensor, occupancy: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        """semantic (B, Hs, Ws) uint8, occupancy (B, 3, Ho, Wo) -> bev (B, C, H, W) on the config's grid."""
        cfg = self.cfg
        onehot = F.one_hot(semantic.long(), NUM_CLASSES).permute(0, 3, 1, 2).float()  # (B, 8, Hs, Ws)
        size = (cfg.grid_h, cfg.grid_w)
        x = torch.cat(
            [F.interpolate(onehot, size=size, mode="area"), F.interpolate(occupancy.float(), size=size, mode="area")],
            dim=1,
        )  # (B, 11, H, W)
        feats = torch.cat([blur_metric(x, s, cfg.cell_x, cfg.cell_y) for s in BLUR_M], dim=1)  # (B, F, H, W)
        feats = feats + BEV_NOISE * torch.randn(feats.shape, generator=g)  # sensor noise, before the projection
        return torch.einsum("cf,bfhw->bchw", self.proj, feats)  # (B, C, H, W)


class HostQueries:
    """The regression host's waypoint queries (B, T, d): a fixed seeded embedding of its own plan plus noise."""

    def __init__(self, cfg: PlanSConfig, seed: int = HOST_SEED + 1) -> None:
        self.cfg = cfg
        g = torch.Generator().manual_seed(seed)
        n_feat = 3 * (2 * QUERY_FREQS + 1)
        self.proj = torch.randn(cfg.query_dim, n_feat, generator=g) / math.sqrt(n_feat)  # (d, F)

    @torch.no_grad()
    def __call__(self, plan: torch.Tensor, g: torch.Generator) -> dict[str, torch.Tensor]:
        """plan (B, T, 2) metres -> {"queries": (B, T, d)}."""
        cfg = self.cfg
        b, t, _ = plan.shape
        time = (torch.arange(1, t + 1, dtype=torch.float32) * cfg.dt).expand(b, t)
        u = torch.stack([plan[..., 0] / 30.0, plan[..., 1] / 15.0, time / 3.0], dim=-1)  # (B, T, 3) ~ O(1)
        freqs = 2.0 ** torch.arange(QUERY_FREQS, dtype=torch.float32) * math.pi
        ang = u.unsqueeze(-1) * freqs  # (B, T, 3, n)
        feats = torch.cat([u.unsqueeze(-1), ang.sin(), ang.cos()], dim=-1).flatten(2)  # (B, T, F)
        q = feats @ self.proj.t()
        return {"queries": q + QUERY_NOISE * torch.randn(q.shape, generator=g)}


def load_anchors(cfg: WoteConfig, path: Path = ANCHOR_FILE) -> torch.Tensor:
    """The shipped anchor vocabulary (A, T, 2), checked against the config's A and T."""
    anchors = torch.from_numpy(np.load(path, allow_pickle=False)).float()
    if anchors.shape != (cfg.num_anchors, cfg.horizon, 2):
        raise ValueError(
            f"{path}: anchors {tuple(anchors.shape)}, config needs ({cfg.num_anchors}, {cfg.horizon}, 2); "
            "rebuild with python -m model.anchors"
        )
    return anchors


def native_scores(anchors: torch.Tensor, reference: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Imitation-like log-score r (B, A): log-softmax over anchors (A, T, 2) of closeness to the host's own plans
    (B, T, 2), plus noise."""
    dist = torch.linalg.vector_norm(anchors[None] - reference[:, None], dim=-1).mean(dim=-1)  # (B, A)
    return torch.log_softmax(-dist / SCORE_TEMP + SCORE_NOISE * torch.randn(dist.shape, generator=g), dim=1)


class HostScores:
    """The anchor host's planning inputs: its fixed vocabulary (A, T, 2) and native scores for each batch."""

    def __init__(self, anchors: torch.Tensor) -> None:
        self.anchors = anchors

    def __call__(self, plan: torch.Tensor, g: torch.Generator) -> dict[str, torch.Tensor]:
        """plan (B, T, 2) -> {"anchors": (B, A, T, 2), "scores": (B, A)}."""
        anchors = self.anchors.expand(plan.shape[0], -1, -1, -1)
        return {"anchors": anchors, "scores": native_scores(self.anchors, plan, g)}
