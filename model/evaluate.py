"""`plans-eval`: evaluate a checkpoint on held-out synthetic scenes and write report.json, report.md and figures.
Every number here is measured in the synthetic world of model.world, not on nuScenes or NAVSIM."""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.config import CHANNELS, PlanSConfig, WoteConfig
from model.scorer import COST_SOURCES, PlanS
from model.world import EVAL_SPLIT, World, WorldSample
from model.world.expert import ego_history
from model.world.raster import agent_distance, cell_points, safety_margin
from model.world.scene import collisions, offroad

STYLES = {"conservative": (0.0, 0.0), "neutral": (0.5, 0.5), "aggressive": (1.0, 1.0)}
GOAL_AUROC, GOAL_CR_CUT, GOAL_ORDER, GOAL_DRIVABILITY = 0.95, 0.40, 0.95, 0.05
L2_TIMES = (1.0, 2.0, 3.0)
EXTRA_LAMBDAS = (2.0, 4.0)  # wote: fusion weights reported beside the default lambda = 1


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


def plan_metrics(samples: list[WorldSample], trajs: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Per scene: collision, off-road (any pose) and the mean L2 to the expert of trajectories (N, T, 2)."""
    hit = np.stack([collisions(s.scene, t, dt).any() for s, t in zip(samples, trajs)])
    off = np.stack([offroad(s.scene, t).any() for s, t in zip(samples, trajs)])
    l2 = np.linalg.norm(trajs - np.stack([s.expert for s in samples]), axis=-1).mean(axis=-1)
    return {"collision": hit, "offroad": off, "l2": l2}


def style_codes(model: PlanS, samples: list[WorldSample], name: str) -> torch.Tensor:
    """The style code (B, d_s) of each named style: the kinematic score for wote, the GRU of a history driven with it otherwise."""
    cfg = model.cfg
    if isinstance(cfg, WoteConfig):
        return torch.tensor(STYLES[name]).expand(len(samples), -1)
    rng = np.random.default_rng(0)
    hist = [ego_history(rng, np.array(STYLES[name]), s.scene.speed, s.history.shape[0], cfg.dt)[0] for s in samples]
    return model.graphs["style"](torch.from_numpy(np.stack(hist)).float())


def style_band(samples: list[WorldSample], cfg: PlanSConfig) -> np.ndarray:
    """(B, H, W) band around agents where the styles' margins differ: 0 < distance <= conservative margin."""
    x, y = cell_points(cfg, cfg.grid_h, cfg.grid_w)
    bands = []
    for s in samples:
        d = agent_distance(s.scene, x, y)
        bands.append((d > 0.0) & (d <= safety_margin(s.scene.speed, np.array(STYLES["conservative"]))))
    return np.stack(bands)


def cost_maps(model: PlanS, batch: dict[str, torch.Tensor], style: torch.Tensor) -> torch.Tensor:
    """The learned cost map M (B, 4, H, W) of the preset's main graph for a style code."""
    if isinstance(model.cfg, WoteConfig):
        return torch.sigmoid(model.graphs["learned"].cost(batch["bev"], batch["ego"], style, None))
    return model.graphs["coupler"].decoder(batch["bev"], style, batch["ego"]).cost_map


def style_metrics(model: PlanS, batch: dict[str, torch.Tensor], samples: list[WorldSample]) -> dict[str, np.ndarray]:
    """Per scene: mean dynamic cost in the band for each style and the drivability channel's relative L1 change."""
    band = torch.from_numpy(style_band(samples, model.cfg))
    maps = {name: cost_maps(model, batch, style_codes(model, samples, name)) for name in STYLES}
    out = {}
    for name, m in maps.items():
        dyn = (m[:, 0] * band).sum(dim=(1, 2)) / band.sum(dim=(1, 2)).clamp(min=1)
        out[f"band_{name}"] = torch.where(band.any(dim=(1, 2)), dyn, torch.nan).numpy()
    ref = maps["neutral"][:, 3]
    change = [(maps[n][:, 3] - ref).abs().sum(dim=(1, 2)) / ref.sum(dim=(1, 2)).clamp(min=1e-6) for n in ("conservative", "aggressive")]
    out["drivability_change"] = torch.maximum(*change).numpy()
    return out


def _select(anchors: torch.Tensor, idx: torch.Tensor) -> np.ndarray:
    """Anchors (B, A, T, 2) at the chosen index (B,) -> (B, T, 2)."""
    return anchors[torch.arange(len(idx)), idx, :, :2].numpy()


def wote_batch(model: PlanS, b: dict[str, torch.Tensor], samples: list[WorldSample]) -> tuple[dict, dict]:
    """Cost maps per source and per-scene planning metrics of native, rule, learned and residual selection."""
    cfg, style = model.cfg, model.graphs["style"](b["history"])
    lam = torch.ones(len(samples))
    chosen, maps = {"native": torch.argmax(b["scores"], dim=1)}, {}
    for source in COST_SOURCES:
        out = model.graphs[source](b["bev"], b["ego"], style, b["anchors"], b["scores"], lam, b["semantic"])
        chosen[source], maps[source] = out.best_anchor, out.cost_map.numpy()
    for lam_x in EXTRA_LAMBDAS:
        chosen[f"learned, lambda={lam_x:g}"] = model.graphs["learned"](b["bev"], b["ego"], style, b["anchors"], b["scores"], lam * lam_x, b["semantic"]).best_anchor
    return maps, {name: plan_metrics(samples, _select(b["anchors"], idx), cfg.dt) for name, idx in chosen.items()}


def horizon_metrics(samples: list[WorldSample], trajs: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Per scene: L2 to the expert at each L2_TIMES and collision within each horizon, for trajectories (N, T, 2)."""
    expert = np.stack([s.expert for s in samples])
    hit = np.stack([collisions(s.scene, t, dt) for s, t in zip(samples, trajs)])  # (N, T)
    out = {}
    for sec in L2_TIMES:
        i = int(round(sec / dt)) - 1
        out[f"l2_{sec:g}s"] = np.linalg.norm(trajs[:, i] - expert[:, i], axis=-1)
        out[f"collision_{sec:g}s"] = hit[:, : i + 1].any(axis=1)
    return out


def resworld_batch(models: dict[str, PlanS], b: dict[str, torch.Tensor], samples: list[WorldSample]) -> tuple[dict, dict]:
    """Cost map of the main model and horizon metrics of every model variant and of the host's own plan."""
    metrics, maps = {}, {}
    for name, model in models.items():
        out = model.graphs["coupler"](b["bev"], b["ego"], model.graphs["style"](b["history"]), b["queries"])
        metrics[name] = horizon_metrics(samples, out.waypoints.numpy(), model.cfg.dt)
        if not maps:
            maps["learned"] = out.cost_map.numpy()
    metrics["host plan"] = horizon_metrics(samples, np.stack([s.reference for s in samples]), models["both"].cfg.dt)
    return maps, metrics


def _append(acc: dict, new: dict) -> None:
    """acc[k] (list) += new[k] for nested dicts of arrays."""
    for k, v in new.items():
        if isinstance(v, dict):
            _append(acc.setdefault(k, {}), v)
        else:
            acc.setdefault(k, []).append(v)


def _mean(acc: dict) -> dict:
    """Nested lists of per-scene arrays -> nested means (nan-aware), as plain floats."""
    return {k: _mean(v) if isinstance(v, dict) else float(np.nanmean(np.concatenate(v))) for k, v in acc.items()}


def evaluate(model: PlanS, scenes: int, seed: int, batch_size: int, variants: dict[str, PlanS] | None = None) -> tuple[dict, dict]:
    """Run the held-out scenes; returns (report dict, one batch kept for the figures)."""
    cfg, world = model.cfg, World(model.cfg)
    is_wote = isinstance(cfg, WoteConfig)
    probs, gts, plan, style = {}, [], {}, {}
    keep = None
    with torch.no_grad():
        for chunk in range(0, scenes, batch_size):
            b, samples = world.batch((EVAL_SPLIT, seed, chunk), min(batch_size, scenes - chunk))
            maps, metrics = wote_batch(model, b, samples) if is_wote else resworld_batch({"both": model, **(variants or {})}, b, samples)
            for source, m in maps.items():
                probs.setdefault(source, []).append(m)
            gts.append(b["cost_gt"].numpy())
            _append(plan, metrics)
            _append(style, style_metrics(model, b, samples))
            keep = keep or (b, samples)
    report = {"preset": cfg.name, "world": "synthetic (model.world)", "scenes": scenes, "seed": seed, "grid": [cfg.grid_h, cfg.grid_w]}
    report["maps"] = {source: map_metrics(p, gts) for source, p in probs.items()}
    report["planning"] = _mean(plan)
    report["style"] = style_summary(style)
    if is_wote:  # relative cut of the collision rate of each fused selection against the native scores alone
        native = report["planning"]["native"]["collision"]
        report["collision_cut"] = {k: 1.0 - v["collision"] / native if native > 0 else float("nan") for k, v in report["planning"].items() if k != "native"}
    report["goals"] = goals(report, is_wote)
    return report, {"batch": keep[0], "samples": keep[1]}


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


def goals(report: dict, is_wote: bool) -> dict[str, dict]:
    """Each goal with its measured value and whether it is met."""
    main = "learned"
    worst = min(report["maps"][main][c]["auroc"] for c in CHANNELS)
    out = {"auroc_every_channel": {"value": worst, "target": f">= {GOAL_AUROC}", "met": worst >= GOAL_AUROC}}
    if is_wote:
        cut = report["collision_cut"]["learned"]
        out["collision_cut_learned"] = {"value": cut, "target": f">= {GOAL_CR_CUT}", "met": bool(cut >= GOAL_CR_CUT)}
    s = report["style"]
    out["style_order"] = {"value": s["ordered_share"], "target": f">= {GOAL_ORDER}", "met": s["ordered_share"] >= GOAL_ORDER}
    out["drivability_change"] = {"value": s["drivability_change_mean"], "target": f"< {GOAL_DRIVABILITY}", "met": s["drivability_change_mean"] < GOAL_DRIVABILITY}
    return out


def _show(ax, image: np.ndarray, cfg: PlanSConfig, title: str, cmap: str = "magma") -> None:
    """A (H, W) map in the ego frame: x up, y to the left."""
    ax.imshow(image, origin="lower", extent=(cfg.y_min, cfg.y_max, cfg.x_min, cfg.x_max), cmap=cmap, vmin=0.0, vmax=1.0, aspect="equal")
    ax.set_xlim(cfg.y_max, cfg.y_min)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def figure_styles(model: PlanS, kept: dict, path: Path) -> None:
    """The four channels of one scene under the three styles, with the ground truth for the scene's own style."""
    import matplotlib.pyplot as plt

    b, samples = kept["batch"], kept["samples"]
    i = int(np.argmax([len(s.scene.boxes) for s in samples]))
    one = {k: v[i : i + 1] for k, v in b.items()}
    rows = {"ground truth": b["cost_gt"][i].numpy()}
    for name in STYLES:
        rows[name] = cost_maps(model, one, style_codes(model, samples[i : i + 1], name))[0].numpy()
    fig, axes = plt.subplots(len(rows), 4, figsize=(10, 2.6 * len(rows)))
    for r, (name, maps) in enumerate(rows.items()):
        for k, channel in enumerate(CHANNELS):
            _show(axes[r, k], maps[k], model.cfg, f"{name}: {channel}")
    fig.suptitle(f"{model.cfg.name}: learned cost map under three styles (synthetic scene, ego speed {samples[i].scene.speed:.1f} m/s)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_anchors(model: PlanS, kept: dict, path: Path) -> None:
    """wote: the anchors over the learned hazard map, coloured by fused score; native and fused choices and the expert."""
    import matplotlib.pyplot as plt

    b, samples, cfg = kept["batch"], kept["samples"], model.cfg
    style = model.graphs["style"](b["history"])
    out = model.graphs["learned"](b["bev"], b["ego"], style, b["anchors"], b["scores"], torch.ones(len(samples)), b["semantic"])
    native = torch.argmax(b["scores"], dim=1)
    hits = [collisions(s.scene, b["anchors"][j, native[j]].numpy(), cfg.dt).any() for j, s in enumerate(samples)]
    i = int(np.argmax(hits))  # a scene where the native choice collides, if there is one
    hazard = out.cost_map[i, :3].amax(dim=0).numpy()
    fused = out.fused_scores[i].numpy()
    fig, ax = plt.subplots(figsize=(6, 5))
    _show(ax, hazard, cfg, "anchors coloured by fused score over max(dynamic, offroad, static)", cmap="Greys")
    order = np.argsort(fused)
    lo, hi = np.percentile(fused, 5), fused.max()
    cmap = plt.get_cmap("viridis")
    for a in order:
        tr = b["anchors"][i, a].numpy()
        ax.plot(tr[:, 1], tr[:, 0], color=cmap(np.clip((fused[a] - lo) / max(hi - lo, 1e-6), 0, 1)), lw=0.6, alpha=0.7)
    for idx, colour, label in ((native[i].item(), "red", "native choice"), (out.best_anchor[i].item(), "lime", "fused choice")):
        tr = b["anchors"][i, idx].numpy()
        ax.plot(tr[:, 1], tr[:, 0], color=colour, lw=2.0, label=label)
    ex = samples[i].expert
    ax.plot(ex[:, 1], ex[:, 0], "c--", lw=1.5, label="expert")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_waypoints(models: dict[str, PlanS], kept: dict, path: Path) -> None:
    """resworld: the waypoints of each coupling variant over the learned hazard map, with the expert and the host's plan."""
    import matplotlib.pyplot as plt

    b, samples, cfg = kept["batch"], kept["samples"], models["both"].cfg
    i = int(np.argmax([len(s.scene.boxes) for s in samples]))
    one = {k: v[i : i + 1] for k, v in b.items()}
    fig, ax = plt.subplots(figsize=(4, 7))
    for name, model in models.items():
        out = model.graphs["coupler"](one["bev"], one["ego"], model.graphs["style"](one["history"]), one["queries"])
        if name == "both":
            _show(ax, out.cost_map[0, :3].amax(dim=0).numpy(), cfg, "waypoints over max(dynamic, offroad, static)", cmap="Greys")
        wp = out.waypoints[0].numpy()
        ax.plot(wp[:, 1], wp[:, 0], "o-", ms=2, lw=1.2, label=f"coupler: {name}")
    for tr, style, label in ((samples[i].expert, "c--", "expert"), (samples[i].reference, "r:", "host plan")):
        ax.plot(tr[:, 1], tr[:, 0], style, lw=1.5, label=label)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v: float) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def markdown(report: dict) -> str:
    """report.md: the same numbers as report.json, as tables."""
    ckpt = report.get("checkpoint")
    lines = [f"# {report['preset']} on the synthetic world", "", f"Held-out synthetic scenes: {report['scenes']} (seed {report['seed']}), grid {report['grid'][0]}x{report['grid'][1]}. "
             "These are not nuScenes or NAVSIM numbers.", ""]
    if ckpt:
        lines += [f"Checkpoint `{ckpt['file']}`, sha256 `{ckpt['sha256']}`.", ""]
    lines += ["## Cost map against ground truth", "", "| source | channel | AUROC | IoU@0.5 |", "|---|---|---|---|"]
    for source, chans in report["maps"].items():
        lines += [f"| {source} | {c} | {_fmt(m['auroc'])} | {_fmt(m['iou'])} |" for c, m in chans.items()]
    lines += ["", "## Planning", ""]
    rows = report["planning"]
    cols = list(next(iter(rows.values())).keys())
    lines += ["| selection | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(_fmt(v[c]) for c in cols) + " |" for name, v in rows.items()]
    if "collision_cut" in report:
        lines += ["", "Collision-rate cut against native: " + ", ".join(f"{k} {_fmt(v)}" for k, v in report["collision_cut"].items())]
    lines += ["", "## Style", "", "| metric | value |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in report["style"].items()]
    lines += ["", "## Goals", "", "| goal | value | target | met |", "|---|---|---|---|"]
    lines += [f"| {k} | {_fmt(g['value'])} | {g['target']} | {'yes' if g['met'] else 'no'} |" for k, g in report["goals"].items()]
    return "\n".join(lines) + "\n"


def write_report(model: PlanS, out: Path, scenes: int, seed: int, batch_size: int, variants: dict[str, PlanS] | None = None, checkpoint: Path | None = None) -> dict:
    """Evaluate and write report.json, report.md and the figures into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    report, kept = evaluate(model, scenes, seed, batch_size, variants)
    if checkpoint is not None:
        report["checkpoint"] = {"file": checkpoint.name, "sha256": hashlib.sha256(checkpoint.read_bytes()).hexdigest()}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(markdown(report))
    with torch.no_grad():
        figure_styles(model, kept, out / "styles.png")
        if isinstance(model.cfg, WoteConfig):
            figure_anchors(model, kept, out / "anchors.png")
        else:
            figure_waypoints({"both": model, **(variants or {})}, kept, out / "waypoints.png")
    return report


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=CKPT", help="resworld: a coupling ablation, e.g. 'prior only=ckpt'")
    parser.add_argument("--grid", type=int, nargs=2, metavar=("H", "W"), help="evaluate at another grid of the same extent")
    args = parser.parse_args(argv)
    grid = {"grid_h": args.grid[0], "grid_w": args.grid[1]} if args.grid else {}
    model = load_checkpoint(args.checkpoint, **grid)
    variants = {name: load_checkpoint(path, **grid) for name, path in (v.split("=", 1) for v in args.variant)}
    report = write_report(model, args.out, args.scenes, args.seed, args.batch_size, variants, args.checkpoint)
    print(markdown(report))


if __name__ == "__main__":
    main()
