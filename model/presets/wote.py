"""The wote preset: an anchor-scoring host (WoTE on NAVSIM) whose anchors PLAN-S re-scores with a cost map,
from three cost sources (learned, rule, residual)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.calibration import get_calibration
from model.config import WoteConfig
from model.contract import COST_SOURCES
from model.graphs import LearnedScorer, ResidualScorer, RuleScorer, ScorerOutput, StyleGraph
from model.losses import anchor_loss, cost_loss, nearest_anchor
from model.metrics.figures import save_figure, show_map
from model.metrics.headline import headline, headline_goals
from model.metrics.selection import EXPERT, NATIVE, candidate_tables, expert_metrics, selection_metrics, sweep
from model.presets.base import Batch, PlanS, Preset, Shape, TrainDefaults, call_graph
from model.world import PlanInputs, WorldSample
from model.world.host import HostScores, load_anchors
from model.world.scene import collisions

TRAINED_SOURCES = ("learned", "residual")  # the cost sources with weights


class WotePreset(Preset):
    name = "wote"
    graph_types = {"style": StyleGraph, "learned": LearnedScorer, "rule": RuleScorer, "residual": ResidualScorer}
    plan_keys = ("anchors", "scores")
    scene_csvs = (NATIVE, "rule", "learned", "residual")
    train_defaults = TrainDefaults(steps=600, batch_size=8, lr=1e-3)
    cfg: WoteConfig

    @property
    def semantic_shape(self) -> tuple[int, int]:
        return self.cfg.semantic_h, self.cfg.semantic_w  # WoTE's own BEV semantic head

    def plan_shapes(self) -> dict[str, Shape]:
        return {"anchors": (None, self.cfg.horizon, None), "scores": (None,)}

    def check_plan_arrays(self, arrays: dict, name: str) -> None:
        n_scores, n_anchors = arrays["scores"].shape[1], arrays["anchors"].shape[1]
        if n_scores != n_anchors:
            raise ValueError(f"{name}: 'scores' has {n_scores} anchors, 'anchors' has {n_anchors}")

    def plan_inputs(self) -> PlanInputs:
        return HostScores(load_anchors(self.cfg))

    def example_batch(self, g: torch.Generator, batch: int, anchors: int | None) -> Batch:
        cfg = self.cfg
        a = anchors or cfg.num_anchors
        t = torch.arange(1, cfg.horizon + 1, dtype=torch.float32) * cfg.dt
        x = t * torch.empty(batch, a, 1).uniform_(0.0, 12.0, generator=g)  # forward progress at 0-12 m/s
        y = t**2 * torch.empty(batch, a, 1).uniform_(-1.0, 1.0, generator=g)  # gentle curvature
        return self.common_examples(g, batch) | {
            "anchors": torch.stack([x, y], dim=-1),  # (B, A, T, 2)
            "scores": torch.randn(batch, a, generator=g),
            "lam": torch.ones(batch),
            "semantic": self.example_semantic(g, batch),
        }

    def losses(self, model: PlanS, batch: Batch) -> dict[str, torch.Tensor]:
        """Cost BCE (times cost_loss_weight; absent at 0, the planning-only ablation) plus anchor CE over the fused
        scores, for the learned and the residual scorer."""
        style = self.training_style(model, batch["history"])
        inputs = batch | {"style": style, "lam": torch.ones(batch["bev"].shape[0])}
        target = nearest_anchor(batch["anchors"], batch["expert"])  # (B,)
        weight, losses = model.cfg.cost_loss_weight, {}
        for source in TRAINED_SOURCES:
            out = call_graph(model.graphs[source], inputs)
            if weight > 0:
                losses[f"cost_{source}"] = weight * cost_loss(out.cost_logits, batch["cost_gt"])
            losses[f"plan_{source}"] = anchor_loss(out.fused_scores, target)
        return losses

    def eval_style(self, model: PlanS, samples: list[WorldSample], style: tuple[float, float]) -> torch.Tensor:
        return torch.tensor(style).expand(len(samples), -1)  # wote's style code is the kinematic score itself

    def cost_map(self, model: PlanS, batch: Batch, style: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(model.graphs["learned"].cost(batch["bev"], batch["ego"], style))

    def evaluate_batch(
        self, model: PlanS, variants: dict[str, PlanS], batch: Batch, samples: list[WorldSample]
    ) -> tuple[dict, dict]:
        """Cost maps per source and the per-scene driving metrics (model.metrics.driving) of every selection: native,
        each source at its calibrated default lambda and over the lambda sweep, and the expert's own plan
        (wote has no coupling variants: `variants` is not read)."""
        outs = scorer_outputs(model, batch)
        defaults = {source: cal.default_lambda for source, cal in get_calibration(model).items()}
        chosen = sweep(batch["scores"], {s: o.anchor_cost for s, o in outs.items()}, defaults)
        tables, experts = candidate_tables(samples, batch["anchors"], self.cfg.dt)
        metrics = {name: selection_metrics(tables, idx, samples, batch["anchors"]) for name, idx in chosen.items()}
        return {s: o.cost_map.numpy() for s, o in outs.items()}, metrics | {EXPERT: expert_metrics(experts, samples)}

    def summarize(self, report: dict, per_scene: dict) -> dict:
        """Each selection's collision cut against native (means), and the headline with intervals."""
        native = report["planning"][NATIVE]["collision"]
        rates = {k: v["collision"] for k, v in report["planning"].items() if k != NATIVE}
        cut = {k: 1.0 - r / native if native > 0 else float("nan") for k, r in rates.items()}
        return {"collision_cut": cut, "headline": headline(per_scene)}

    def goals(self, report: dict) -> dict[str, dict]:
        return headline_goals(report)

    def figure(self, model: PlanS, variants: dict[str, PlanS], kept: dict, out: Path) -> None:
        figure_anchors(model, kept, out / "anchors.png")

    def parts(self, model: PlanS) -> dict[str, nn.Module]:
        g = model.graphs
        return {
            "style score (kinematic)": g["style"],
            "decoder (learned)": g["learned"],
            "decoder (residual)": g["residual"],
        }


def scorer_outputs(model: PlanS, batch: Batch) -> dict[str, ScorerOutput]:
    """Each cost source's scorer graph on the batch (style from the history, lambda = 1): its calibrated anchor
    cost c (B, A) is what every selection of the lambda sweep re-fuses."""
    inputs = batch | {"style": model.graphs["style"](batch["history"]), "lam": torch.ones(batch["bev"].shape[0])}
    return {source: call_graph(model.graphs[source], inputs) for source in COST_SOURCES}


def figure_anchors(model: PlanS, kept: dict, path: Path) -> None:
    """The anchors over the learned hazard map, coloured by fused score; native and fused choices and the expert."""
    import matplotlib.pyplot as plt

    b, samples, cfg = kept["batch"], kept["samples"], model.cfg
    style = model.graphs["style"](b["history"])
    lam = torch.full((len(samples),), model.graphs["learned"].default_lambda)  # the lambda served by default
    out = model.graphs["learned"](b["bev"], b["ego"], style, b["anchors"], b["scores"], lam)
    native = torch.argmax(b["scores"], dim=1)
    hits = [collisions(s.scene, b["anchors"][j, native[j]].numpy(), cfg.dt).any() for j, s in enumerate(samples)]
    i = int(np.argmax(hits))  # a scene where the native choice collides, if there is one
    fused = out.fused_scores[i].numpy()
    fig, ax = plt.subplots(figsize=(6, 5))
    hazard = out.cost_map[i, :3].amax(dim=0).numpy()
    show_map(ax, hazard, cfg, "anchors coloured by fused score over max(dynamic, offroad, static)", cmap="Greys")
    lo, hi = np.percentile(fused, 5), fused.max()
    cmap = plt.get_cmap("viridis")
    for a in np.argsort(fused):  # the best drawn last, on top
        tr = b["anchors"][i, a].numpy()
        ax.plot(tr[:, 1], tr[:, 0], color=cmap(np.clip((fused[a] - lo) / max(hi - lo, 1e-6), 0, 1)), lw=0.6, alpha=0.7)
    for idx, colour, label in ((native[i], "red", "native choice"), (out.best_anchor[i], "lime", "fused choice")):
        tr = b["anchors"][i, idx.item()].numpy()
        ax.plot(tr[:, 1], tr[:, 0], color=colour, lw=2.0, label=label)
    ex = samples[i].expert
    ax.plot(ex[:, 1], ex[:, 0], "c--", lw=1.5, label="expert")
    ax.legend(fontsize=7, loc="lower left")
    save_figure(fig, path)
