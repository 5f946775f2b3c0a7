"""Preset configurations and the BEV grid frame (ego frame: x forward, y left, metres)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

# defined in the torch-free contract; re-exported because the model's modules read them from here
from model.contract import CHANNEL_WEIGHTS, CHANNELS, CONTRACT_VERSION, EGO_DIM, HISTORY_DIM, NUM_CHANNELS  # noqa: F401


@dataclass(frozen=True)
class PlanSConfig:
    """Fields shared by every preset; each preset subclass sets its own defaults."""

    preset: ClassVar[str] = ""
    bev_channels: int = 64  # C of the frozen host BEV latent
    grid_h: int = 64  # rows, along x
    grid_w: int = 64  # columns, along y
    x_min: float = 0.0
    x_max: float = 32.0
    y_min: float = -32.0
    y_max: float = 32.0
    style_dim: int = 2  # d_s
    style_encoder: str = "kinematic"  # history -> style: "kinematic" score or "gru" code
    horizon: int = 8  # T poses / waypoints
    dt: float = 0.5  # seconds between poses and between history samples
    p_drop: float = 0.1  # style dropout probability (training only)
    film_hidden: int = 64  # hidden width of each AdaFiLM MLP
    ego_scale: tuple[float, float, float] = (10.0, 0.5, 2.0)  # typical |e|, so MLP inputs are O(1)
    decoder_hidden: int = 32  # width of the light conv head
    rule_sigma: float = 0.5  # Gaussian smoothing of rule masks, in cost-grid cells (model.eval.rule_fit)
    # the rule cost's configuration space (model.rule); margins and sigma chosen by model.eval.rule_fit on training
    # scenes. Only wote has a rule source; the fields live here because the residual scorer shares model.rule.
    rule_half_length: float = 2.3  # ego half length, m (the world's EGO_HALF): dilation along x
    rule_half_width: float = 0.95  # ego half width, m: dilation along y, plus each channel's margin
    rule_margin_dynamic: float = 0.0  # lateral clearance kept from moving agents, m
    rule_margin_offroad: float = 0.25  # lateral clearance kept from the road's edge, m
    rule_margin_static: float = 0.5  # lateral clearance kept from static obstacles, m
    rule_lane_half_width: float = 1.75  # drivability corridor: within this of the route centreline, m
    rule_cell_m: float = 0.25  # the rule dilates on a grid of cells of about this size, then averages to the grid
    weight_decay: float = 1e-4  # AdamW, as in the paper
    # ablation switches; the defaults are the shipped behaviour (a checkpoint stores every field, so one trained
    # before a default changed loads as it was trained)
    cost_target: str = "style_free"  # BCE target: "style_free" (the paper's: neutral margin, smoothed) or "styled"
    target_sigma_m: float = 1.0  # Gaussian smoothing of the style_free target, metres (resolution-free)
    host_future: str = "oracle"  # host's predicted occupancy: "oracle" (true future), "noisy" or "lagged"
    use_film: bool = True  # False: the decoder without dual AdaFiLM (style and ego inputs kept, unread)
    use_style: bool = True  # False: the decoder always sees the neutral style code (training and evaluation)
    cost_loss_weight: float = 1.0  # weight of the cost BCE; 0 trains on the planning loss alone

    def __post_init__(self) -> None:
        check_ablations(self)
        check_rule(self)

    @property
    def name(self) -> str:
        return self.preset

    @property
    def cell_x(self) -> float:
        return (self.x_max - self.x_min) / self.grid_h

    @property
    def cell_y(self) -> float:
        return (self.y_max - self.y_min) / self.grid_w

    @property
    def rule_factor(self) -> tuple[int, int]:
        """Fine rule cells per cost-grid cell along rows and columns (at least 1)."""
        return max(1, round(self.cell_x / self.rule_cell_m)), max(1, round(self.cell_y / self.rule_cell_m))

    @property
    def rule_cell(self) -> tuple[float, float]:
        """Size (m) of the rule's fine cells along x and y."""
        fh, fw = self.rule_factor
        return self.cell_x / fh, self.cell_y / fw

    @property
    def neutral_style(self) -> torch.Tensor:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        return {"preset": self.preset, **dataclasses.asdict(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


@dataclass(frozen=True)
class WoteConfig(PlanSConfig):
    """Anchor-score host (WoTE on NAVSIM): 64x64 grid, 2-d kinematic style score."""

    preset: ClassVar[str] = "wote"
    num_anchors: int = 256  # A
    semantic_h: int = 128  # host semantic raster (WoTE's BEV semantic head)
    semantic_w: int = 256

    @property
    def neutral_style(self) -> torch.Tensor:
        return torch.full((self.style_dim,), 0.5)


@dataclass(frozen=True)
class ResWorldConfig(PlanSConfig):
    """Regression host (ResWorld on nuScenes): 200x200 grid, 64-d GRU style code."""

    preset: ClassVar[str] = "resworld"
    bev_channels: int = 256
    grid_h: int = 200
    grid_w: int = 200
    x_min: float = -30.0
    x_max: float = 30.0
    y_min: float = -15.0
    y_max: float = 15.0
    style_dim: int = 64
    style_encoder: str = "gru"
    horizon: int = 6
    weight_decay: float = 0.01
    query_dim: int = 256  # d
    history_len: int = 8  # L used by the synthetic world and examples; any L >= 2 runs
    prior_grid: int = 50  # cost tokens for the upstream prior: the map average-pooled to 50x50
    prior_heads: int = 8
    deform_heads: int = 8  # H_a
    deform_points: int = 4  # sampled points per head
    deform_offset_m: float = 4.0  # max sampling offset from the reference point, metres
    refine_layers: int = 2
    ffn_hidden: int = 512
    use_prior: bool = True  # upstream interface (ablation switch)
    use_gate: bool = True  # downstream interface (ablation switch)
    # > 0: a linear head on the GRU code predicts the kinematic style score of its history, an auxiliary loss of
    # this weight (training only: the head is in the checkpoint, not in any exported graph); 0 builds no head
    style_aux_weight: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.grid_h % self.prior_grid or self.grid_w % self.prior_grid:
            raise ValueError(f"grid {self.grid_h}x{self.grid_w} must be a multiple of prior_grid={self.prior_grid}")

    @property
    def neutral_style(self) -> torch.Tensor:
        return torch.zeros(self.style_dim)


COST_TARGETS = ("styled", "style_free")
HOST_FUTURES = ("oracle", "noisy", "lagged")


def check_ablations(cfg: PlanSConfig) -> None:
    """Refuse an ablation switch outside its choices, naming the field (plans-train --set makes it a usage error)."""
    for name, choices in (("cost_target", COST_TARGETS), ("host_future", HOST_FUTURES)):
        if getattr(cfg, name) not in choices:
            raise ValueError(f"{name}={getattr(cfg, name)!r}: expected one of {', '.join(choices)}")
    for name in ("use_film", "use_style"):
        if not isinstance(getattr(cfg, name), bool):
            raise ValueError(f"{name}={getattr(cfg, name)!r}: expected true or false")
    for name, positive in (("cost_loss_weight", False), ("target_sigma_m", True)):
        value = getattr(cfg, name)
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or value < 0 or (positive and value == 0):
            raise ValueError(f"{name}={value!r}: expected a number {'> 0' if positive else '>= 0'}")


RULE_LENGTHS = (
    "rule_half_length",
    "rule_half_width",
    "rule_margin_dynamic",
    "rule_margin_offroad",
    "rule_margin_static",
    "rule_lane_half_width",
    "rule_sigma",
)


def check_rule(cfg: PlanSConfig) -> None:
    """Refuse a negative rule length or sigma, or a fine cell that is not positive, naming the field."""
    for name in (*RULE_LENGTHS, "rule_cell_m"):
        value = getattr(cfg, name)
        number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if not number or value < 0 or (name == "rule_cell_m" and value == 0):
            raise ValueError(f"{name}={value!r}: expected a finite number {'> 0' if name == 'rule_cell_m' else '>= 0'}")


PRESETS: dict[str, type[PlanSConfig]] = {"wote": WoteConfig, "resworld": ResWorldConfig}


def config_from_dict(d: dict[str, Any]) -> PlanSConfig:
    """Rebuild a preset config from `to_dict()` output."""
    d = dict(d)
    d.setdefault("cost_target", "styled")  # saved before the field existed: trained on the styled target
    name = d.pop("preset")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    if "ego_scale" in d:
        d["ego_scale"] = tuple(d["ego_scale"])
    return PRESETS[name](**d)


def cell_centers(cfg: PlanSConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Metric centres of the grid cells: x of each row (H,), y of each column (W,)."""
    xs = cfg.x_min + (torch.arange(cfg.grid_h, dtype=torch.float32) + 0.5) * cfg.cell_x
    ys = cfg.y_min + (torch.arange(cfg.grid_w, dtype=torch.float32) + 0.5) * cfg.cell_y
    return xs, ys


def metric_to_grid(xy: torch.Tensor, cfg: PlanSConfig) -> torch.Tensor:
    """Metric (..., 2+) points (x, y[, psi]) -> grid_sample coordinates (..., 2) = (width, height)."""
    gx = 2.0 * (xy[..., 1] - cfg.y_min) / (cfg.y_max - cfg.y_min) - 1.0  # width axis <- y
    gy = 2.0 * (xy[..., 0] - cfg.x_min) / (cfg.x_max - cfg.x_min) - 1.0  # height axis <- x
    return torch.stack([gx, gy], dim=-1)


def sample_map(bev: torch.Tensor, xy: torch.Tensor, cfg: PlanSConfig) -> torch.Tensor:
    """Bilinear samples of a (B, K, H, W) map at metric points (B, N, M, 2+) -> (B, K, N, M); 0 outside."""
    grid = metric_to_grid(xy, cfg)
    return torch.nn.functional.grid_sample(bev, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
