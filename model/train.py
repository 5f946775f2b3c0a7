"""`plans-train`: train the PLAN-S modules of one preset on the synthetic world or on real-host shards.
The host (BEV encoder, native scores, waypoint queries) is frozen: it only supplies the batches."""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Iterator
from pathlib import Path

import torch
from torch.utils.data import DataLoader, IterableDataset
from tqdm import tqdm

from model.checkpoint import save_checkpoint
from model.config import PRESETS, PlanSConfig, WoteConfig
from model.data import iter_shards
from model.losses import anchor_loss, cost_loss, nearest_anchor, waypoint_loss
from model.scorer import PlanS
from model.style import style_dropout

TRAINED_SOURCES = ("learned", "residual")  # the wote cost sources with weights


class SyntheticStream(IterableDataset):
    """Endless synthetic training batches: batch k is seeded by (TRAIN_SPLIT, seed, k)."""

    def __init__(self, cfg: PlanSConfig, seed: int, batch_size: int) -> None:
        self.cfg, self.seed, self.batch_size = cfg, seed, batch_size

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        from model.world import TRAIN_SPLIT, World

        world, step = World(self.cfg), 0
        while True:
            yield world.batch((TRAIN_SPLIT, self.seed, step), self.batch_size)[0]
            step += 1


def batches(cfg: PlanSConfig, data: str, seed: int, batch_size: int, workers: int) -> Iterator[dict[str, torch.Tensor]]:
    """Training batches from the synthetic world (`data == "synthetic"`) or from the shards in directory `data`."""
    if data != "synthetic":
        return iter_shards(data, cfg, batch_size, loop=True)
    stream = SyntheticStream(cfg, seed, batch_size)
    return iter(DataLoader(stream, batch_size=None, num_workers=workers)) if workers else iter(stream)


def style_code(model: PlanS, history: torch.Tensor) -> torch.Tensor:
    """s from the history through the preset's style graph, then style dropout (training only)."""
    cfg = model.cfg
    return style_dropout(model.graphs["style"](history), cfg.neutral_style, cfg.p_drop, model.training)


def wote_losses(model: PlanS, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Cost BCE plus anchor CE over the fused scores, for the learned and the residual scorer."""
    style = style_code(model, b["history"])
    target = nearest_anchor(b["anchors"], b["expert"])  # (B,)
    lam = torch.ones(b["bev"].shape[0])
    losses = {}
    for source in TRAINED_SOURCES:
        out = model.graphs[source](b["bev"], b["ego"], style, b["anchors"], b["scores"], lam, b["semantic"])
        losses[f"cost_{source}"] = cost_loss(out.cost_logits, b["cost_gt"])
        losses[f"plan_{source}"] = anchor_loss(out.fused_scores, target)
    return losses


def resworld_losses(model: PlanS, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Cost BCE plus waypoint L2 of the coupler."""
    out = model.graphs["coupler"](b["bev"], b["ego"], style_code(model, b["history"]), b["queries"])
    return {"cost": cost_loss(out.cost_logits, b["cost_gt"]), "plan": waypoint_loss(out.waypoints, b["expert"])}


def losses_for(model: PlanS, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The preset's training losses for one batch."""
    return wote_losses(model, b) if isinstance(model.cfg, WoteConfig) else resworld_losses(model, b)


def train(
    cfg: PlanSConfig,
    steps: int,
    out: Path,
    data: str = "synthetic",
    seed: int = 0,
    batch_size: int = 8,
    lr: float = 1e-4,
    workers: int = 0,
    train_grid: tuple[int, int] | None = None,
    log_path: Path | None = None,
    save_every: int = 0,
    plan_weight: float = 1.0,
) -> Path:
    """Train for `steps` AdamW steps, optionally on a coarser grid of the same extent; returns the checkpoint path."""
    torch.manual_seed(seed)
    train_cfg = dataclasses.replace(cfg, grid_h=train_grid[0], grid_w=train_grid[1]) if train_grid else cfg
    model = PlanS(train_cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
    log_path = log_path or out / f"{cfg.name}_train_log.jsonl"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    source, start = batches(train_cfg, data, seed, batch_size, workers), time.time()
    with log_path.open("w", buffering=1) as log, tqdm(range(1, steps + 1), desc=f"train {cfg.name}") as bar:
        for step in bar:
            losses = losses_for(model, next(source))
            total = sum(v * (plan_weight if k.startswith("plan") else 1.0) for k, v in losses.items())
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            row = {"step": step, "loss": total.item(), **{k: v.item() for k, v in losses.items()}, "elapsed_s": time.time() - start}
            log.write(json.dumps(row) + "\n")
            bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k not in ("step", "elapsed_s")})
            if save_every and step % save_every == 0 and step < steps:
                save_full(model, cfg, out)
    return save_full(model, cfg, out)


def save_full(model: PlanS, cfg: PlanSConfig, out: Path) -> Path:
    """Checkpoint the weights under the preset's full config (conv weights and the metric PE are resolution-free)."""
    full = PlanS(cfg)
    full.load_state_dict(model.state_dict())
    return save_checkpoint(full, out / f"{cfg.name}.safetensors")


def parse_value(text: str):
    """A --set value: JSON if it parses (numbers, true/false), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", choices=sorted(PRESETS), required=True)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True, help="directory for <preset>.safetensors and .json")
    parser.add_argument("--data", default="synthetic", help="'synthetic' or a directory of .npz shards")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--workers", type=int, default=1, help="data-generating processes for --data synthetic")
    parser.add_argument("--train-grid", type=int, nargs=2, metavar=("H", "W"), help="train on this grid, save for the preset's")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override, e.g. use_gate=false")
    parser.add_argument("--plan-weight", type=float, default=1.0, help="weight of the planning loss against the cost BCE")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 avoids spinning threads on a shared machine)")
    parser.add_argument("--save-every", type=int, default=0, help="also checkpoint every N steps")
    parser.add_argument("--log", type=Path, help="JSON-lines training log (default OUT/<preset>_train_log.jsonl)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = dict(kv.split("=", 1) for kv in args.set)
    cfg = PRESETS[args.preset](**{k: parse_value(v) for k, v in overrides.items()})
    path = train(cfg, args.steps, args.out, args.data, args.seed, args.batch_size, args.lr, args.workers, tuple(args.train_grid) if args.train_grid else None, args.log, args.save_every, args.plan_weight)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
