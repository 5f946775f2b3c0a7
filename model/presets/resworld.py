"""The resworld preset: a regression host (ResWorld on nuScenes) whose waypoint queries PLAN-S couples to
the cost map (an upstream prior and downstream cost gates); ablations are evaluated as `variants`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.config import ResWorldConfig
from model.graphs import CouplerOutput, Graph, RegressionCoupler, StyleGraph
from model.losses import cost_loss, waypoint_loss
from model.metrics.driving import previous_pose
from model.metrics.figures import most_crowded, save_figure, show_map
from model.metrics.measures import NEITHER, both_beats_neither, horizon_headline, horizon_metrics
from model.presets.base import Batch, PlanS, Preset, Shape, TrainDefaults
from model.style import kinematic_style_score, style_dropout
from model.world import PlanInputs, WorldSample
from model.world.expert import ego_history
from model.world.host import HostQueries

MAIN = "both"  # the main model's name among the variants: both interfaces on
HOST_PLAN = "host plan"


class ResWorldPreset(Preset):
    name = "resworld"
    graph_types = {"style": StyleGraph, "coupler": RegressionCoupler}
    plan_keys = ("queries",)
    train_defaults = TrainDefaults(steps=3000, batch_size=4, lr=1e-3, train_grid=(50, 50))  # the plan loss flat
    cfg: ResWorldConfig

    @property
    def history_len(self) -> int:
        return self.cfg.history_len

    def plan_shapes(self) -> dict[str, Shape]:
        return {"queries": (self.cfg.horizon, self.cfg.query_dim)}

    def plan_inputs(self) -> PlanInputs:
        return HostQueries(self.cfg)

    def build_graphs(self) -> dict[str, Graph]:
        """With `style_aux_weight` > 0 the style graph carries a linear head (GRU code -> kinematic style score)
        that only the auxiliary loss reads: the graph's forward, so every exported graph, is unchanged."""
        graphs = super().build_graphs()
        if self.cfg.style_aux_weight > 0:
            graphs["style"].aux_head = nn.Linear(self.cfg.style_dim, 2)
        return graphs

    def example_batch(self, g: torch.Generator, batch: int, anchors: int | None) -> Batch:
        """`anchors` is not read: no resworld graph takes anchors."""
        cfg = self.cfg
        return self.common_examples(g, batch) | {
            "semantic": self.example_semantic(g, batch),
            "queries": torch.randn(batch, cfg.horizon, cfg.query_dim, generator=g),
        }

    def losses(self, model: PlanS, batch: Batch) -> dict[str, torch.Tensor]:
        """Cost BCE plus waypoint L2 of the coupler (and, with `style_aux_weight`, the weighted squared error of the
        aux head's style score against the history's kinematic score, on the code before style dropout)."""
        cfg = self.cfg
        code = model.graphs["style"](batch["history"])
        style = style_dropout(code, cfg.neutral_style, cfg.p_drop, model.training)  # as training_style does
        out = model.graphs["coupler"](batch["bev"], batch["ego"], style, batch["queries"])
        losses = {"plan": waypoint_loss(out.waypoints, batch["expert"])}
        if cfg.cost_loss_weight > 0:  # absent at 0: the planning-only ablation, as wote's
            losses["cost"] = cfg.cost_loss_weight * cost_loss(out.cost_logits, batch["cost_gt"])
        if cfg.style_aux_weight > 0:
            target = kinematic_style_score(batch["history"], cfg.dt)
            err = model.graphs["style"].aux_head(code) - target
            losses["style_aux"] = cfg.style_aux_weight * (err * err).sum(dim=-1).mean()
        return losses

    def eval_style(self, model: PlanS, samples: list[WorldSample], style: tuple[float, float]) -> torch.Tensor:
        """The GRU code of a history driven with the style, at each scene's speed."""
        rng = np.random.default_rng(0)
        hist = [ego_history(rng, np.array(style), s.scene.speed, s.history.shape[0], self.cfg.dt)[0] for s in samples]
        return model.graphs["style"](torch.from_numpy(np.stack(hist)).float())

    def cost_map(self, model: PlanS, batch: Batch, style: torch.Tensor) -> torch.Tensor:
        return model.graphs["coupler"].decoder(batch["bev"], style, batch["ego"]).cost_map

    def evaluate_batch(
        self, model: PlanS, variants: dict[str, PlanS], batch: Batch, samples: list[WorldSample]
    ) -> tuple[dict, dict]:
        """Cost map of the main model and per-scene horizon metrics of every model variant and of the host's own
        plan (box collisions: the ego's heading at its first pose comes from its pose one step before now)."""
        metrics, maps = {}, {}
        previous = np.stack([previous_pose(s.history) for s in samples])
        for name, m in ({MAIN: model} | variants).items():
            out = couple(m, batch)
            metrics[name] = horizon_metrics(samples, out.waypoints.double().numpy(), previous, m.cfg.dt)
            if not maps:
                maps["learned"] = out.cost_map.numpy()
        metrics[HOST_PLAN] = host_plan_metrics(samples, previous, self.cfg.dt)
        return maps, metrics

    def summarize(self, report: dict, per_scene: dict) -> dict:
        """The headline: every selection's means with 95% bootstrap intervals over the test scenes, and (with a
        `neither` variant) the paired difference both - neither."""
        return {"headline": horizon_headline(per_scene, MAIN, NEITHER)}

    def goals(self, report: dict) -> dict[str, dict]:
        return {"both_beats_neither_collision_3s": both_beats_neither(report["headline"], MAIN, NEITHER)}

    def figure(self, model: PlanS, variants: dict[str, PlanS], kept: dict, out: Path) -> None:
        figure_waypoints({MAIN: model} | variants, kept, out / "waypoints.png")

    def parts(self, model: PlanS) -> dict[str, nn.Module]:
        """The RefinementPlanner stands in for the host's own head: its whole size is listed last."""
        planner = model.graphs["coupler"].planner
        gates = nn.ModuleList(layer.attn.gate for layer in planner.layers)
        return {
            "style encoder (GRU)": model.graphs["style"],
            "decoder (AdaFiLM + head)": model.graphs["coupler"].decoder,
            "upstream cost prior": planner.prior,
            "downstream cost gates": gates,
            "refinement planner, all of it": planner,
        }


def couple(model: PlanS, batch: Batch) -> CouplerOutput:
    """The coupler's cost map and waypoints for the style the model's GRU reads off the history."""
    style = model.graphs["style"](batch["history"])
    return model.graphs["coupler"](batch["bev"], batch["ego"], style, batch["queries"])


def host_plan_metrics(samples: list[WorldSample], previous: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """The horizon metrics of the host's own plan, the queries every coupler is fed."""
    host = np.stack([s.reference for s in samples]).astype(np.float64)
    return horizon_metrics(samples, host, previous, dt)


def figure_waypoints(models: dict[str, PlanS], kept: dict, path: Path) -> None:
    """The waypoints of each coupling variant over the learned hazard map, with the expert and the host's plan."""
    import matplotlib.pyplot as plt

    b, samples, cfg = kept["batch"], kept["samples"], models[MAIN].cfg
    i = most_crowded(kept)
    one = {k: v[i : i + 1] for k, v in b.items()}
    fig, ax = plt.subplots(figsize=(4, 7))
    for name, model in models.items():
        out = couple(model, one)
        if name == MAIN:
            hazard = out.cost_map[0, :3].amax(dim=0).numpy()
            show_map(ax, hazard, cfg, "waypoints over max(dynamic, offroad, static)", cmap="Greys")
        wp = out.waypoints[0].numpy()
        ax.plot(wp[:, 1], wp[:, 0], "o-", ms=2, lw=1.2, label=f"coupler: {name}")
    for tr, style, label in ((samples[i].expert, "c--", "expert"), (samples[i].reference, "r:", "host plan")):
        ax.plot(tr[:, 1], tr[:, 0], style, lw=1.5, label=label)
    ax.legend(fontsize=6)
    save_figure(fig, path)
