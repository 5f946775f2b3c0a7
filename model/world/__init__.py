"""The synthetic host world: procedural scenes, their rasters and ground-truth cost maps, a frozen host
encoder, expert plans and host scores. Synthetic by construction; see docs/world.md."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.config import PlanSConfig, WoteConfig
from model.world.expert import ego_history, expert_trajectory, host_reference
from model.world.host import HostEncoder, HostQueries
from model.world.raster import cost_gt, future_occupancy, semantic_raster
from model.world.scene import SPEED_RANGE, Scene, sample_scene

HISTORY_LEN = 8  # L for presets that do not set history_len
SCORE_TEMP = 4.0  # m of mean distance to the host's plan per unit of log-score
SCORE_NOISE = 0.2
TRAIN_SPLIT, EVAL_SPLIT = 0, 1  # first entry of every scene's seed: training and held-out scenes never meet


@dataclass(frozen=True)
class WorldSample:
    """One scene and the ego's kinematics in it."""

    scene: Scene
    history: np.ndarray  # (L, 5)
    ego: np.ndarray  # (3,)
    expert: np.ndarray  # (T, 2)
    reference: np.ndarray  # (T, 2): the host's own (partly obstacle-blind) plan


def sample_world(rng: np.random.Generator, cfg: PlanSConfig, style: np.ndarray | None = None) -> WorldSample:
    """Style and speed, a history driven with them, a scene around the ego, the expert's and the host's plans."""
    style = rng.uniform(0.0, 1.0, 2) if style is None else np.asarray(style, dtype=np.float64)
    history, ego = ego_history(rng, style, rng.uniform(*SPEED_RANGE), getattr(cfg, "history_len", HISTORY_LEN), cfg.dt)
    scene = sample_scene(rng, cfg, float(ego[0]), style)
    expert = expert_trajectory(scene, cfg.horizon, cfg.dt)
    return WorldSample(scene, history, ego, expert, host_reference(rng, scene, expert, cfg.dt))


def semantic_shape(cfg: PlanSConfig) -> tuple[int, int]:
    """Resolution of the host's semantic raster: WoTE's own for wote, the cost grid otherwise."""
    return getattr(cfg, "semantic_h", cfg.grid_h), getattr(cfg, "semantic_w", cfg.grid_w)


def native_scores(anchors: torch.Tensor, reference: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Imitation-like log-score r (B, A): log-softmax over anchors (A, T, 2) of closeness to the host's own plans (B, T, 2), plus noise."""
    dist = torch.linalg.vector_norm(anchors[None] - reference[:, None], dim=-1).mean(dim=-1)  # (B, A)
    return torch.log_softmax(-dist / SCORE_TEMP + SCORE_NOISE * torch.randn(dist.shape, generator=g), dim=1)


class World:
    """Batches of synthetic samples for one preset config, in the shard format of model.data."""

    def __init__(self, cfg: PlanSConfig) -> None:
        self.cfg = cfg
        self.host = HostEncoder(cfg)
        self.queries = None if isinstance(cfg, WoteConfig) else HostQueries(cfg)
        if isinstance(cfg, WoteConfig):
            from model.world.anchors import load_anchors

            self.anchors = load_anchors(cfg)  # (A, T, 2)

    def batch(self, key: tuple[int, ...], size: int, style: np.ndarray | None = None) -> tuple[dict[str, torch.Tensor], list[WorldSample]]:
        """`size` samples, sample i seeded by (*key, i): deterministic in the key."""
        cfg = self.cfg
        samples = [sample_world(np.random.default_rng([*key, i]), cfg, style) for i in range(size)]
        hs, ws = semantic_shape(cfg)
        semantic = torch.from_numpy(np.stack([semantic_raster(s.scene, cfg, hs, ws) for s in samples]))
        occupancy = torch.from_numpy(np.stack([future_occupancy(s.scene, cfg, cfg.grid_h, cfg.grid_w) for s in samples]))
        g = torch.Generator().manual_seed(int(np.random.default_rng([*key, size]).integers(2**62)))
        as_t = lambda name: torch.from_numpy(np.stack([getattr(s, name) for s in samples])).float()  # noqa: E731
        out = {
            "bev": self.host(semantic, occupancy, g),
            "ego": as_t("ego"),
            "history": as_t("history"),
            "semantic": semantic,
            "cost_gt": torch.from_numpy(np.stack([cost_gt(s.scene, cfg) for s in samples])),
            "expert": as_t("expert"),
        }
        reference = as_t("reference")
        if self.queries is None:
            out["anchors"] = self.anchors.expand(size, -1, -1, -1)
            out["scores"] = native_scores(self.anchors, reference, g)
        else:
            out["queries"] = self.queries(reference, g)
        return out, samples
