"""The synthetic host world: procedural scenes, their rasters and ground-truth cost maps, a frozen host
encoder, expert plans and host scores. Synthetic by construction; see docs/world.md.
It knows no preset: each preset builds its `World` with its own host planning inputs (model.presets)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from model.config import PlanSConfig
from model.world.expert import REGIMES, ego_history, expert_trajectory, host_reference
from model.world.host import HostEncoder
from model.world.raster import cost_gt, cost_masks, future_occupancy, semantic_raster
from model.world.scene import SPEED_RANGE, Scene, sample_scene

TRAIN_SPLIT, EVAL_SPLIT = 0, 1  # first entry of every scene's seed: training and held-out scenes never meet
HOST_STREAM = 1  # last entry of the seed of the host's own errors (host_future=noisy), apart from the scene's

# the host's own plans (B, T, 2) and the batch's generator -> the host's planning inputs by name
PlanInputs = Callable[[torch.Tensor, torch.Generator], dict[str, torch.Tensor]]


@dataclass(frozen=True)
class WorldSample:
    """One scene and the ego's kinematics in it."""

    scene: Scene
    history: np.ndarray  # (L, 5)
    ego: np.ndarray  # (3,)
    expert: np.ndarray  # (T, 2)
    reference: np.ndarray  # (T, 2): the host's own (partly obstacle-blind) plan


def sample_world(
    rng: np.random.Generator,
    cfg: PlanSConfig,
    history_len: int,
    style: np.ndarray | None = None,
    regime: str = "stress",
) -> WorldSample:
    """Style and speed, a history driven with them, a scene around the ego, the expert's and the host's plans;
    `regime` (REGIMES) sets the share of hosts blind to obstacles, nothing else, so both regimes share scenes."""
    style = rng.uniform(0.0, 1.0, 2) if style is None else np.asarray(style, dtype=np.float64)
    history, ego = ego_history(rng, style, rng.uniform(*SPEED_RANGE), history_len, cfg.dt)
    scene = sample_scene(rng, cfg, float(ego[0]), style)
    expert = expert_trajectory(scene, cfg.horizon, cfg.dt)
    return WorldSample(scene, history, ego, expert, host_reference(rng, scene, expert, cfg.dt, REGIMES[regime]))


class World:
    """Batches of synthetic samples for one preset config, in the shard format of model.data."""

    def __init__(
        self,
        cfg: PlanSConfig,
        plan_inputs: PlanInputs,
        semantic_shape: tuple[int, int],
        history_len: int,
        regime: str = "stress",
    ) -> None:
        if regime not in REGIMES:
            raise ValueError(f"regime={regime!r}: expected one of {', '.join(REGIMES)}")
        self.cfg, self.plan_inputs, self.regime = cfg, plan_inputs, regime
        self.semantic_shape, self.history_len = semantic_shape, history_len
        self.host = HostEncoder(cfg)

    def batch(
        self, key: tuple[int, ...], size: int, style: np.ndarray | None = None
    ) -> tuple[dict[str, torch.Tensor], list[WorldSample]]:
        """`size` samples, sample i seeded by (*key, i): deterministic in the key."""
        cfg = self.cfg
        samples = [
            sample_world(np.random.default_rng([*key, i]), cfg, self.history_len, style, self.regime)
            for i in range(size)
        ]
        semantic = torch.from_numpy(np.stack([semantic_raster(s.scene, cfg, *self.semantic_shape) for s in samples]))
        occupancy = np.stack(
            [
                future_occupancy(
                    s.scene, cfg, cfg.grid_h, cfg.grid_w, cfg.host_future, np.random.default_rng([*key, i, HOST_STREAM])
                )
                for i, s in enumerate(samples)
            ]
        )
        g = torch.Generator().manual_seed(int(np.random.default_rng([*key, size]).integers(2**62)))
        as_t = lambda name: torch.from_numpy(np.stack([getattr(s, name) for s in samples])).float()  # noqa: E731
        out = {
            "bev": self.host(semantic, torch.from_numpy(occupancy), g),
            "ego": as_t("ego"),
            "history": as_t("history"),
            "semantic": semantic,
            "cost_gt": torch.from_numpy(np.stack([cost_gt(s.scene, cfg) for s in samples])),
            "expert": as_t("expert"),
        }
        if cfg.cost_target == "style_free":  # the soft target's binary masks: what the evaluation measures against
            out["cost_mask"] = torch.from_numpy(np.stack([cost_masks(s.scene, cfg) for s in samples]))
        return out | self.plan_inputs(as_t("reference"), g), samples
