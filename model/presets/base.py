"""`Preset`: everything that differs between the PLAN-S presets, as hooks of one abstract class (one subclass
per preset, in model.presets.wote and model.presets.resworld); `PlanS`: the graphs of one preset, what a
checkpoint holds. Code above this module asks the preset instead of testing which config it holds."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
from torch import nn

from model.config import PlanSConfig
from model.contract import HISTORY_DIM
from model.graphs import Graph
from model.rule import NUM_CLASSES
from model.style import style_dropout
from model.world import PlanInputs, World, WorldSample

Batch = dict[str, torch.Tensor]
Shape = tuple[int | None, ...]  # per-sample shape of an array; None: any size
HISTORY_LEN = 8  # L of the synthetic histories of a preset whose config sets none


@dataclass(frozen=True)
class TrainDefaults:
    """What `plans-train` runs for a flag left out: the settings the preset's shipped weights were trained with."""

    steps: int  # AdamW steps
    batch_size: int
    lr: float
    train_grid: tuple[int, int] | None = None  # (H, W) trained on, same extent; None: the preset's own grid


def call_graph(graph: Graph, inputs: Batch) -> tuple:
    """Run a graph on the entries of `inputs` it takes (a batch may hold more than one graph reads)."""
    return graph(**{name: inputs[name] for name in graph.input_names})


class Preset(ABC):
    """The per-preset hooks: graph building, host data (shards and the synthetic world), example inputs,
    training losses, per-batch evaluation, report entries and figures. Built from a config: `preset_for(cfg)`."""

    name: ClassVar[str]  # = the config's `preset`
    graph_types: ClassVar[dict[str, type[Graph]]]  # by graph name, in export order
    plan_keys: ClassVar[tuple[str, ...]]  # the host's planning inputs a sample holds besides the common arrays
    train_defaults: ClassVar[TrainDefaults]  # docs/world.md lists the shipped weights' commands
    scene_csvs: ClassVar[tuple[str, ...]] = ()  # selections written as NAVSIM per-scene CSVs by plans-eval
    registry: ClassVar[dict[str, type[Preset]]] = {}  # preset name -> subclass, filled as subclasses are defined

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        Preset.registry[cls.name] = cls

    def __init__(self, cfg: PlanSConfig) -> None:
        self.cfg = cfg

    def build_graphs(self) -> dict[str, Graph]:
        return {name: graph(self.cfg) for name, graph in self.graph_types.items()}

    # -- host data -------------------------------------------------------------------------------------
    @property
    def history_len(self) -> int:
        return HISTORY_LEN

    @property
    def semantic_shape(self) -> tuple[int, int]:
        """Resolution of the host's semantic raster."""
        return self.cfg.grid_h, self.cfg.grid_w

    @abstractmethod
    def plan_shapes(self) -> dict[str, Shape]:
        """Per-sample shapes of the `plan_keys` arrays."""

    def check_plan_arrays(self, arrays: dict, name: str) -> None:  # noqa: B027 - optional hook, no-op by default
        """Raise ValueError on planning arrays that disagree with each other; the shapes are checked already."""

    @abstractmethod
    def plan_inputs(self) -> PlanInputs:
        """The frozen host's planning inputs, computed from its own plan for each synthetic batch."""

    def world(self, regime: str = "stress") -> World:
        return World(self.cfg, self.plan_inputs(), self.semantic_shape, self.history_len, regime)

    # -- example inputs --------------------------------------------------------------------------------
    def example_inputs(self, graph: str, batch: int = 2, anchors: int | None = None, seed: int = 0) -> Batch:
        """Random, contract-shaped keyword inputs of one graph (`anchors` anchors for a scorer)."""
        if graph not in self.graph_types:
            raise ValueError(
                f"unknown graph {graph!r} for preset {self.name}; expected one of {list(self.graph_types)}"
            )
        full = self.example_batch(torch.Generator().manual_seed(seed), batch, anchors)
        return {name: full[name] for name in self.graph_types[graph].input_names}

    @abstractmethod
    def example_batch(self, g: torch.Generator, batch: int, anchors: int | None) -> Batch:
        """Random values of every graph input of the preset (and of `semantic`, which every sample holds)."""

    def common_examples(self, g: torch.Generator, batch: int) -> Batch:
        cfg = self.cfg
        bev = torch.randn(batch, cfg.bev_channels, cfg.grid_h, cfg.grid_w, generator=g)  # first: the draws' order
        speed, yaw_rate = torch.rand(batch, generator=g) * 15, torch.randn(batch, generator=g) * 0.1
        ego = [speed, yaw_rate, torch.randn(batch, generator=g)]
        return {
            "bev": bev,
            "ego": torch.stack(ego, -1),  # (B, 3): speed 0-15 m/s, small yaw rate, accel
            "style": torch.rand(batch, cfg.style_dim, generator=g),
            "history": torch.randn(batch, HISTORY_LEN, HISTORY_DIM, generator=g),
        }

    def example_semantic(self, g: torch.Generator, batch: int) -> torch.Tensor:
        return torch.randint(0, NUM_CLASSES, (batch, *self.semantic_shape), generator=g).to(torch.uint8)

    # -- training --------------------------------------------------------------------------------------
    @staticmethod
    def training_style(model: PlanS, history: torch.Tensor) -> torch.Tensor:
        """s from the history through the style graph, then style dropout (training only)."""
        cfg = model.cfg
        return style_dropout(model.graphs["style"](history), cfg.neutral_style, cfg.p_drop, model.training)

    @abstractmethod
    def losses(self, model: PlanS, batch: Batch) -> dict[str, torch.Tensor]:
        """The training losses of one batch by name; those named plan* are weighted by the planning weight."""

    # -- evaluation ------------------------------------------------------------------------------------
    @abstractmethod
    def eval_style(self, model: PlanS, samples: list[WorldSample], style: tuple[float, float]) -> torch.Tensor:
        """The style code (B, d_s) for a kinematic style score (s_lon, s_lat) of each scene."""

    @abstractmethod
    def cost_map(self, model: PlanS, batch: Batch, style: torch.Tensor) -> torch.Tensor:
        """The learned cost map M (B, 4, H, W) of the preset's main graph for a style code."""

    @abstractmethod
    def evaluate_batch(
        self, model: PlanS, variants: dict[str, PlanS], batch: Batch, samples: list[WorldSample]
    ) -> tuple[dict, dict]:
        """(cost maps (B, 4, H, W) by source, per-scene planning metrics by selection) of one batch."""

    def summarize(self, report: dict, per_scene: dict) -> dict:
        """The preset's own report entries, from the finished map, planning and style entries and the per-scene
        planning metrics (selection -> metric -> (N,))."""
        return {}

    def goals(self, report: dict) -> dict[str, dict]:
        """The preset's own goals, beside the shared ones of model.metrics.measures.goals."""
        return {}

    @abstractmethod
    def figure(self, model: PlanS, variants: dict[str, PlanS], kept: dict, out: Path) -> None:
        """Write the preset's planning figure into directory `out`, from the kept batch and samples."""

    @abstractmethod
    def parts(self, model: PlanS) -> dict[str, nn.Module]:
        """What PLAN-S adds to the host, part by part (for `plans`' parameter counts)."""


def preset_for(cfg: PlanSConfig) -> Preset:
    """The preset of a config."""
    if cfg.preset not in Preset.registry:
        raise ValueError(
            f"no PLAN-S preset {cfg.preset!r} ({type(cfg).__name__}); expected one of {sorted(Preset.registry)}"
        )
    return Preset.registry[cfg.preset](cfg)


class PlanS(nn.Module):
    """Every trainable PLAN-S piece of one preset, by graph name: what a checkpoint holds."""

    def __init__(self, cfg: PlanSConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.graphs = nn.ModuleDict(preset_for(cfg).build_graphs())

    @property
    def graph_names(self) -> tuple[str, ...]:
        return tuple(self.graphs.keys())
