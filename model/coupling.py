"""Attention-level coupling for regression planners: the upstream cost prior and the cost-gated
deformable refinement, plus a small regression planner head built from them."""

from __future__ import annotations

import math

import torch
from torch import nn

from model.config import EGO_DIM, NUM_CHANNELS, ResWorldConfig, sample_map

GOLDEN_ANGLE = math.pi * (3 - math.sqrt(5))  # spreads initial sampling offsets evenly around the reference


def sine_position_encoding(xs: torch.Tensor, ys: torch.Tensor, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """2-D sine encoding of cell centres given in [0, 1] per axis: (H,), (W,) -> (H*W, dim), half for x, half for y."""
    n = dim // 4
    freqs = temperature ** (-torch.arange(n, dtype=torch.float32) / n)  # (n,)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")  # (H, W) each, row-major like flatten(M)
    ax = 2 * math.pi * gx.reshape(-1, 1) * freqs  # (H*W, n)
    ay = 2 * math.pi * gy.reshape(-1, 1) * freqs
    return torch.cat([ax.sin(), ax.cos(), ay.sin(), ay.cos()], dim=-1)  # (H*W, dim)


class CostPrior(nn.Module):
    """Upstream prior: Q' = Q + CrossAttn(Q, phi_M(flatten(M)) + PE) over the map pooled to prior_grid^2 tokens."""

    def __init__(self, cfg: ResWorldConfig) -> None:
        super().__init__()
        self.pool = nn.AvgPool2d(kernel_size=(cfg.grid_h // cfg.prior_grid, cfg.grid_w // cfg.prior_grid))
        self.phi_m = nn.Linear(NUM_CHANNELS, cfg.query_dim)
        self.attn = nn.MultiheadAttention(cfg.query_dim, cfg.prior_heads, batch_first=True)
        u = (torch.arange(cfg.prior_grid, dtype=torch.float32) + 0.5) / cfg.prior_grid  # pooled centres in [0, 1]
        self.register_buffer("pe", sine_position_encoding(u, u, cfg.query_dim), persistent=False)

    def forward(self, queries: torch.Tensor, cost_map: torch.Tensor) -> torch.Tensor:
        tokens = self.pool(cost_map).flatten(2).transpose(1, 2)  # (B, N, 4), row-major cells
        kv = self.phi_m(tokens) + self.pe  # (B, N, d)
        out, _ = self.attn(queries, kv, kv, need_weights=False)  # (B, T, d)
        return queries + out


class NoPrior(nn.Module):
    """Ablation: the queries pass through unchanged."""

    def forward(self, queries: torch.Tensor, cost_map: torch.Tensor) -> torch.Tensor:
        return queries


class CostGate(nn.Module):
    """Per-head scale g_h * sigmoid(M_hat_k(h)(p)) at each sampled point, with k(h) = h mod 4."""

    def __init__(self, cfg: ResWorldConfig) -> None:
        super().__init__()
        self.cfg = cfg
        heads = cfg.deform_heads
        self.gate_logit = nn.Parameter(torch.zeros(heads))  # g_h = sigmoid(.) in [0, 1]
        select = torch.zeros(heads, NUM_CHANNELS)
        select[torch.arange(heads), torch.arange(heads) % NUM_CHANNELS] = 1.0
        self.register_buffer("select", select, persistent=False)  # (H_a, 4) one-hot primary channel

    def forward(self, cost_logits: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        b, h, t, p, _ = points.shape
        m = sample_map(cost_logits, points.reshape(b, h * t, p, 2), self.cfg).view(b, NUM_CHANNELS, h, t, p)
        m_k = torch.einsum("bkhtp,hk->bhtp", m, self.select)  # logit of each head's primary channel
        return torch.sigmoid(self.gate_logit).view(1, h, 1, 1) * torch.sigmoid(m_k)  # (B, H_a, T, P)


class NoGate(nn.Module):
    """Ablation: every sampled point keeps its full contribution."""

    def forward(self, cost_logits: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return torch.ones_like(points[..., 0])  # (B, H_a, T, P)


class CostGatedDeformableAttention(nn.Module):
    """Multi-head deformable attention over the BEV around each query's reference point (grid_sample),
    each head's contribution at a sampled point scaled by the cost gate."""

    def __init__(self, cfg: ResWorldConfig, gate: nn.Module) -> None:
        super().__init__()
        self.cfg, self.gate = cfg, gate
        h, p, d = cfg.deform_heads, cfg.deform_points, cfg.query_dim
        self.offsets = nn.Linear(d, h * p * 2)
        self.weights = nn.Linear(d, h * p)
        self.value = nn.Linear(cfg.bev_channels, d)  # applied to sampled features: same as projecting the map first
        self.out = nn.Linear(d, d)
        nn.init.zeros_(self.offsets.weight)
        ring = torch.stack(
            [torch.cos(torch.arange(h * p) * GOLDEN_ANGLE), torch.sin(torch.arange(h * p) * GOLDEN_ANGLE)], -1
        )
        with torch.no_grad():  # start from spread-out points, like Deformable DETR's initial offsets
            self.offsets.bias.copy_(torch.atanh(0.5 * ring).flatten())

    def forward(
        self, queries: torch.Tensor, ref: torch.Tensor, bev: torch.Tensor, cost_logits: torch.Tensor
    ) -> torch.Tensor:
        cfg = self.cfg
        b, t, d = queries.shape
        h, p, c = cfg.deform_heads, cfg.deform_points, cfg.bev_channels
        off = torch.tanh(self.offsets(queries)).view(b, t, h, p, 2) * cfg.deform_offset_m
        points = (ref.view(b, t, 1, 1, 2) + off).permute(0, 2, 1, 3, 4)  # (B, H_a, T, P, 2) metres
        attn = self.weights(queries).view(b, t, h, p).softmax(dim=-1).permute(0, 2, 1, 3)  # (B, H_a, T, P)
        feats = sample_map(bev, points.reshape(b, h * t, p, 2), cfg).view(b, c, h, t, p)  # (B, C, H_a, T, P)
        w_v = self.value.weight.t().reshape(c, h, d // h)  # each head projects to its own d/H_a slice
        v = torch.einsum("bchtp,chd->bhtpd", feats, w_v) + self.value.bias.view(1, h, 1, 1, d // h)
        scale = attn * self.gate(cost_logits, points)  # (B, H_a, T, P)
        heads = (scale.unsqueeze(-1) * v).sum(dim=3)  # (B, H_a, T, d/H_a)
        return self.out(heads.permute(0, 2, 1, 3).reshape(b, t, d))  # (B, T, d)


class RefinementLayer(nn.Module):
    """Q += GatedDeformAttn(Q); Q += FFN(Q); waypoints += delta(Q)."""

    def __init__(self, cfg: ResWorldConfig) -> None:
        super().__init__()
        d = cfg.query_dim
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = CostGatedDeformableAttention(cfg, CostGate(cfg) if cfg.use_gate else NoGate())
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_hidden), nn.GELU(), nn.Linear(cfg.ffn_hidden, d))
        self.delta = nn.Linear(d, 2)

    def forward(
        self, q: torch.Tensor, ref: torch.Tensor, bev: torch.Tensor, cost_logits: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        q = q + self.attn(self.norm1(q), ref, bev, cost_logits)
        q = q + self.ffn(self.norm2(q))
        return q, ref + self.delta(q)


class RefinementPlanner(nn.Module):
    """Regression head: ego-initialised waypoint queries -> cost prior -> N gated refinements -> (B, T, 2)."""

    def __init__(self, cfg: ResWorldConfig) -> None:
        super().__init__()
        d = cfg.query_dim
        self.ego_embed = nn.Sequential(nn.Linear(EGO_DIM, d), nn.GELU(), nn.Linear(d, d))
        self.step_embed = nn.Parameter(torch.randn(cfg.horizon, d) * 0.02)
        self.prior = CostPrior(cfg) if cfg.use_prior else NoPrior()
        self.init_waypoints = nn.Linear(d, 2)
        self.layers = nn.ModuleList(RefinementLayer(cfg) for _ in range(cfg.refine_layers))
        self.register_buffer("ego_scale", torch.tensor(cfg.ego_scale), persistent=False)

    def forward(
        self,
        bev: torch.Tensor,
        cost_logits: torch.Tensor,
        cost_map: torch.Tensor,
        queries: torch.Tensor,
        ego: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        q = queries + self.ego_embed(ego / self.ego_scale).unsqueeze(1) + self.step_embed  # (B, T, d)
        prior = self.prior(q, cost_map)  # Q', (B, T, d)
        q, ref = prior, self.init_waypoints(prior)  # ref: (B, T, 2) metres
        for layer in self.layers:
            q, ref = layer(q, ref, bev, cost_logits)
        return prior, ref
