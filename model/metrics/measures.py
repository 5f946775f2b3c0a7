"""The evaluation's metrics, as plain functions of arrays and scenes: cost maps against ground truth, resworld's
waypoints against the scene geometry (box collisions by model.metrics.driving's separating-axis test; wote's driving
metrics are model.metrics.driving), resworld's headline with bootstrap intervals, style ordering, and the goals they
are held to."""

from __future__ import annotations

import numpy as np
import torch

from model.config import PlanSConfig
from model.contract import CHANNELS
from model.metrics.driving import agent_boxes, boxes_overlap, ego_boxes, kinematics
from model.metrics.stats import bootstrap, mean_interval
from model.world import WorldSample
from model.world.raster import agent_distance, cell_points, safety_margin
from model.world.scene import Scene

STYLES = {"conservative": (0.0, 0.0), "neutral": (0.5, 0.5), "aggressive": (1.0, 1.0)}
GOAL_AUROC, GOAL_ORDER, GOAL_DRIVABILITY = 0.95, 0.95, 0.05
L2_TIMES = (1.0, 2.0, 3.0)
NEITHER = "neither"  # resworld's variant without either interface, the like-for-like baseline of `both`
GOAL_METRIC = "collision_3s"  # what `both` has to beat `neither` on


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve by the Mann-Whitney rank statistic, ties sharing their mean rank (nan if one class)."""
    scores, labels = np.asarray(scores, dtype=np.float64).ravel(), np.asarray(labels).ravel() > 0.5
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    _, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    mean_rank = np.cumsum(counts) - 0.5 * (counts - 1)  # 1-based mean rank of each distinct value
    ranks = mean_rank[inverse]
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def iou(probs: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> float:
    """Intersection over union of (probs >= threshold) and the binary labels (nan if both are empty)."""
    pred, gt = np.asarray(probs) >= threshold, np.asarray(labels) > 0.5
    union = (pred | gt).sum()
    return float((pred & gt).sum() / union) if union else float("nan")


def map_metrics(probs: list[np.ndarray], gts: list[np.ndarray]) -> dict[str, dict[str, float]]:
    """Per-channel AUROC and IoU over all cells of all scenes: probs, gts lists of (B, 4, H, W)."""
    p, g = np.concatenate(probs), np.concatenate(gts)
    return {name: {"auroc": auroc(p[:, k], g[:, k]), "iou": iou(p[:, k], g[:, k])} for k, name in enumerate(CHANNELS)}


def box_collisions(scene: Scene, trajs: np.ndarray, previous: np.ndarray, dt: float) -> np.ndarray:
    """(A, T) True where the ego's oriented box at pose t of trajectories (A, T, 2), at time (t+1) dt, overlaps an
    agent's box there (agents move straight at their speed). The heading is the direction of travel from the pose
    before (`previous` (2,), the ego dt before now, for the first pose), held while the ego stands still. Any
    overlap counts, whoever moves into whom, as nuScenes' planning collision rate counts them."""
    if not len(scene.boxes):
        return np.zeros(trajs.shape[:2], dtype=bool)
    heading = kinematics(trajs, previous, dt)["heading"][:, 1:]  # (A, T)
    agents = agent_boxes(scene, dt * np.arange(1, trajs.shape[1] + 1))[None]  # (1, T, N, 5)
    return boxes_overlap(ego_boxes(trajs, heading)[..., None, :], agents).any(axis=-1)


def horizon_metrics(
    samples: list[WorldSample], trajs: np.ndarray, previous: np.ndarray, dt: float
) -> dict[str, np.ndarray]:
    """Per scene: L2 to the expert at each L2_TIMES and a box collision within each horizon, for trajectories
    (N, T, 2) and each scene's ego pose dt before now, `previous` (N, 2)."""
    expert = np.stack([s.expert for s in samples])
    hit = np.concatenate(
        [box_collisions(s.scene, t[None], p, dt) for s, t, p in zip(samples, trajs, previous, strict=True)]
    )  # (N, T)
    out = {}
    for sec in L2_TIMES:
        i = int(round(sec / dt)) - 1
        out[f"l2_{sec:g}s"] = np.linalg.norm(trajs[:, i] - expert[:, i], axis=-1)
        out[f"collision_{sec:g}s"] = hit[:, : i + 1].any(axis=1)
    return out


def horizon_headline(per_scene: dict[str, dict[str, np.ndarray]], main: str, baseline: str) -> dict[str, dict]:
    """selection -> metric -> {"value", "lo", "hi"}: every selection's mean over scenes with its 95% bootstrap
    interval and, when `baseline` is among them, the row `main - baseline` of paired differences of the means
    (the same resampled scenes for both, so the interval carries the pairing)."""
    out = {name: {k: mean_interval(v) for k, v in m.items()} for name, m in per_scene.items()}
    if baseline in per_scene:
        a, b = per_scene[main], per_scene[baseline]
        out[f"{main} - {baseline}"] = {k: bootstrap(lambda x, y: x.mean() - y.mean(), a[k], b[k]) for k in a}
    return out


def both_beats_neither(headline: dict[str, dict], main: str, baseline: str) -> dict:
    """The goal that `main` has fewer collisions at 3 s than `baseline` trained as long: met when the paired 95%
    interval of the difference lies wholly below 0 (recorded unmet, value None, without a `baseline` variant)."""
    target = f"{main} - {baseline} < 0, interval below 0"
    diff = headline.get(f"{main} - {baseline}", {}).get(GOAL_METRIC)
    if diff is None:
        return {"value": None, "target": f"{target} (no `{baseline}` variant evaluated)", "met": False}
    return {"value": diff["value"], "interval": [diff["lo"], diff["hi"]], "target": target, "met": diff["hi"] < 0}


def style_band(samples: list[WorldSample], cfg: PlanSConfig) -> np.ndarray:
    """(B, H, W) band around agents where the styles' margins differ: 0 < distance <= conservative margin."""
    x, y = cell_points(cfg, cfg.grid_h, cfg.grid_w)
    bands = []
    for s in samples:
        d = agent_distance(s.scene, x, y)
        bands.append((d > 0.0) & (d <= safety_margin(s.scene.speed, np.array(STYLES["conservative"]))))
    return np.stack(bands)


def style_metrics(maps: dict[str, torch.Tensor], band: torch.Tensor) -> dict[str, np.ndarray]:
    """Per scene, from the cost maps (B, 4, H, W) of each style and the band (B, H, W): the mean dynamic cost
    in the band for each style and the drivability channel's relative L1 change."""
    out = {}
    for name, m in maps.items():
        dyn = (m[:, 0] * band).sum(dim=(1, 2)) / band.sum(dim=(1, 2)).clamp(min=1)
        out[f"band_{name}"] = torch.where(band.any(dim=(1, 2)), dyn, torch.nan).numpy()
    ref = maps["neutral"][:, 3]
    change = [
        (maps[n][:, 3] - ref).abs().sum(dim=(1, 2)) / ref.sum(dim=(1, 2)).clamp(min=1e-6)
        for n in ("conservative", "aggressive")
    ]
    out["drivability_change"] = torch.maximum(*change).numpy()
    return out


def style_summary(acc: dict) -> dict[str, float]:
    """Mean band cost per style, the share of scenes ordered conservative > neutral > aggressive, drivability change."""
    band = {name: np.concatenate(acc[f"band_{name}"]) for name in STYLES}
    valid = ~np.isnan(band["neutral"])
    ordered = (band["conservative"] > band["neutral"]) & (band["neutral"] > band["aggressive"])
    change = np.concatenate(acc["drivability_change"])
    return {
        **{f"band_cost_{n}": float(np.nanmean(v)) for n, v in band.items()},
        "ordered_share": float(ordered[valid].mean()) if valid.any() else float("nan"),
        "scenes_with_agents": int(valid.sum()),
        "drivability_change_mean": float(change.mean()),
        "drivability_change_max": float(change.max()),
    }


def goals(report: dict, preset_goals: dict[str, dict]) -> dict[str, dict]:
    """Each goal with its measured value and whether it is met; the preset's own goals after the map's."""
    worst = min(report["maps"]["learned"][c]["auroc"] for c in CHANNELS)
    out = {"auroc_every_channel": {"value": worst, "target": f">= {GOAL_AUROC}", "met": worst >= GOAL_AUROC}}
    out |= preset_goals
    s = report["style"]
    share = s["ordered_share"]
    out["style_order"] = {"value": share, "target": f">= {GOAL_ORDER}", "met": share >= GOAL_ORDER}
    change = s["drivability_change_mean"]
    out["drivability_change"] = {"value": change, "target": f"< {GOAL_DRIVABILITY}", "met": change < GOAL_DRIVABILITY}
    return out
