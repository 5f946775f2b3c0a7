"""Which anchor each wote selection picks, and its driving metrics: the native scores alone, and fusion with each
cost source's (calibrated) anchor cost over one lambda sweep. Every candidate's metrics are computed once per scene
(model.metrics.driving), so a selection is an index into them."""

from __future__ import annotations

import numpy as np
import torch

from model.fusion import fuse_rewards
from model.metrics.driving import (
    best_safe_progress,
    candidate_metrics,
    pdm_scores,
    previous_pose,
)
from model.world import WorldSample
from model.world.expert import lane_follow

# the sweep every source is evaluated over and its default chosen from: log-spaced, wide enough that the optimum
# is inside it (a choice at either end is reported as a missed goal, not taken as an optimum)
LAMBDAS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
NATIVE = "native"
EXPERT = "expert"  # the expert's own plan, scored like a selection: the reference


def swept(source: str, lam: float) -> str:
    """The name of a source's selection at one lambda of the sweep."""
    return f"{source}, lambda={lam:g}"


def choose(scores: torch.Tensor, cost: torch.Tensor, lam: float) -> np.ndarray:
    """argmax_a of the fused scores (the graphs' best_anchor) at one lambda: (B,) indices."""
    return torch.argmax(fuse_rewards(scores, cost, lam), dim=1).numpy()


def sweep(scores: torch.Tensor, costs: dict[str, torch.Tensor], defaults: dict[str, float]) -> dict[str, np.ndarray]:
    """The chosen anchor (B,) of every selection from the native scores (B, A) and each source's calibrated
    anchor cost (B, A): native, each source at its default lambda (named after the source) and each source at
    every lambda of the sweep."""
    out = {NATIVE: torch.argmax(scores, dim=1).numpy()}
    out |= {source: choose(scores, c, defaults[source]) for source, c in costs.items()}
    out |= {swept(source, lam): choose(scores, c, lam) for source, c in costs.items() for lam in LAMBDAS}
    return out


def candidate_tables(
    samples: list[WorldSample], anchors: torch.Tensor, dt: float
) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
    """NAVSIM's columns (and progress in metres) of every candidate anchor (B, A, T, 2) in each scene, and of the
    expert's own plan. Progress is normalised by the best safe anchor's, capped at what the scene's style drives
    on a free road in the horizon (the role of NAVSIM's speed limit for its PDM-Closed reference): an anchor
    faster than any driver of that style would go earns no more than full progress."""
    tables, experts = [], []
    for s, a in zip(samples, anchors[..., :2].double().numpy(), strict=True):
        previous = previous_pose(s.history)
        table = candidate_metrics(s.scene, a, previous, dt)
        free = float(lane_follow(s.scene, a.shape[1], dt, brake_for_blockers=False)[-1, 0])
        best = min(best_safe_progress(table), free)
        tables.append(pdm_scores(table, best))
        experts.append(pdm_scores(candidate_metrics(s.scene, s.expert[None].astype(np.float64), previous, dt), best))
    return tables, experts


def selection_metrics(
    tables: list[dict[str, np.ndarray]], idx: np.ndarray, samples: list[WorldSample], anchors: torch.Tensor
) -> dict[str, np.ndarray]:
    """Per scene of one selection (B,) of anchors (B, A, T, 2): its candidate's row of each scene's table, with
    `with_derived`'s entries."""
    out = {k: np.array([t[k][i] for t, i in zip(tables, idx, strict=True)]) for k in tables[0]}
    traj = anchors[torch.arange(len(idx)), torch.from_numpy(idx), :, :2].double().numpy()  # (B, T, 2)
    return with_derived(out, traj, samples)


def with_derived(out: dict[str, np.ndarray], traj: np.ndarray, samples: list[WorldSample]) -> dict[str, np.ndarray]:
    """NAVSIM's per-scene columns plus collision and off-road (0/1), safe EP (ego progress where the plan neither
    collides nor leaves the road, else 0), the mean L2 to the expert of the trajectories (B, T, 2) and the expert's
    progress (m)."""
    expert = np.stack([s.expert for s in samples])
    collision = (out["no_at_fault_collisions"] < 1.0).astype(float)
    return out | {
        "collision": collision,
        "offroad": 1.0 - out["drivable_area_compliance"],
        "safe_ep": out["ego_progress"] * (1.0 - collision) * out["drivable_area_compliance"],
        "l2": np.linalg.norm(traj - expert, axis=-1).mean(axis=-1),
        "expert_progress_m": np.maximum(expert[:, -1, 0], 0.0),
    }


def expert_metrics(experts: list[dict[str, np.ndarray]], samples: list[WorldSample]) -> dict[str, np.ndarray]:
    """The expert plan's per-scene entries, like a selection's: the reference every selection is read against."""
    out = {k: np.array([e[k][0] for e in experts]) for k in experts[0]}
    return with_derived(out, np.stack([s.expert for s in samples]), samples)
