"""`plans-train`: train the PLAN-S modules of one preset on the synthetic world or on real-host shards.
The host (BEV encoder, native scores, waypoint queries) is frozen: it only supplies the batches."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader, IterableDataset
from tqdm import tqdm

from model.checkpoint import save_checkpoint
from model.cli import HelpFormatter, parse_value
from model.config import PRESETS, PlanSConfig
from model.data import iter_shards
from model.presets import PlanS, Preset, preset_for
from model.world import TRAIN_SPLIT


@dataclass(frozen=True)
class TrainConfig:
    """One training run, everything but the preset config. `plans-train` takes the flags it is not given from
    the preset's `train_defaults`, the shipped weights' run; steps, batch size and lr have no second default here."""

    steps: int  # AdamW steps
    batch_size: int
    lr: float
    out: Path  # directory for <preset>.safetensors, .json and the log
    data: str = "synthetic"  # "synthetic" or a directory of .npz shards
    seed: int = 0
    workers: int = 0  # data-generating processes for synthetic data (0: in this process)
    train_grid: tuple[int, int] | None = None  # train on this (H, W) grid of the same extent, save for the preset's
    log_path: Path | None = None  # JSON-lines log; default out/<preset>_train_log.jsonl
    save_every: int = 0  # also checkpoint every N steps (0: only at the end)
    plan_weight: float = 1.0  # weight of the planning losses against the cost BCE

    def log_file(self, cfg: PlanSConfig) -> Path:
        return self.log_path or self.out / f"{cfg.name}_train_log.jsonl"


class SyntheticStream(IterableDataset):
    """Endless synthetic training batches: batch k is seeded by (TRAIN_SPLIT, seed, k)."""

    def __init__(self, cfg: PlanSConfig, seed: int, batch_size: int) -> None:
        self.cfg, self.seed, self.batch_size = cfg, seed, batch_size

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        world, step = preset_for(self.cfg).world(), 0
        while True:
            yield world.batch((TRAIN_SPLIT, self.seed, step), self.batch_size)[0]
            step += 1


def batches(cfg: PlanSConfig, run: TrainConfig) -> Iterator[dict[str, torch.Tensor]]:
    """Training batches from the synthetic world (`run.data == "synthetic"`) or from the shards in `run.data`."""
    if run.data != "synthetic":
        return iter_shards(run.data, cfg, run.batch_size, loop=True)
    stream = SyntheticStream(cfg, run.seed, run.batch_size)
    return iter(DataLoader(stream, batch_size=None, num_workers=run.workers)) if run.workers else iter(stream)


def train(cfg: PlanSConfig, run: TrainConfig) -> Path:
    """Train for `run.steps` AdamW steps, optionally on a coarser grid of the same extent; returns the checkpoint."""
    torch.manual_seed(run.seed)
    train_cfg = dataclasses.replace(cfg, grid_h=run.train_grid[0], grid_w=run.train_grid[1]) if run.train_grid else cfg
    model, preset = PlanS(train_cfg).train(), preset_for(train_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=run.lr, weight_decay=cfg.weight_decay)
    log_path = run.log_file(cfg)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    source, start = batches(train_cfg, run), time.time()
    with log_path.open("w", buffering=1) as log, tqdm(range(1, run.steps + 1), desc=f"train {cfg.name}") as bar:
        for step in bar:
            losses = preset.losses(model, next(source))
            total = sum(v * (run.plan_weight if k.startswith("plan") else 1.0) for k, v in losses.items())
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            row = {
                "step": step,
                "loss": total.item(),
                **{k: v.item() for k, v in losses.items()},
                "elapsed_s": time.time() - start,
            }
            log.write(json.dumps(row) + "\n")
            bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k not in ("step", "elapsed_s")})
            if run.save_every and step % run.save_every == 0 and step < run.steps:
                save_full(model, cfg, run.out)
    return save_full(model, cfg, run.out)


def save_full(model: PlanS, cfg: PlanSConfig, out: Path) -> Path:
    """Checkpoint the weights under the preset's full config (conv weights and the metric PE are resolution-free)."""
    full = PlanS(cfg)
    full.load_state_dict(model.state_dict())
    return save_checkpoint(full, out / f"{cfg.name}.safetensors")


def preset_config(parser: argparse.ArgumentParser, preset: str, overrides: list[str]) -> PlanSConfig:
    """The preset's config with the --set FIELD=VALUE overrides; a bad one is a usage error naming it."""
    cls, values = PRESETS[preset], {}
    fields = [f.name for f in dataclasses.fields(cls)]
    for item in overrides:
        name, eq, text = item.partition("=")
        if not eq or name not in fields:
            parser.error(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(fields)}")
        values[name] = parse_value(text)
    try:
        return cls(**values)
    except ValueError as exc:  # a config's own check (e.g. resworld's grid against prior_grid)
        parser.error(f"--set: {exc}")


def preset_defaults(field: str) -> str:
    """Each preset's default of one TrainDefaults field, for --help: `wote 600, resworld 1000`."""

    def shown(value: object) -> str:
        if value is None:
            return "its own grid"
        return " ".join(map(str, value)) if isinstance(value, tuple) else f"{value:g}"

    return ", ".join(f"{name} {shown(getattr(p.train_defaults, field))}" for name, p in sorted(Preset.registry.items()))


def run_config(args: argparse.Namespace) -> TrainConfig:
    """The run the flags ask for, each flag left out taken from the preset's shipped settings."""
    defaults = Preset.registry[args.preset].train_defaults
    chosen = {
        f: getattr(args, f) if getattr(args, f) is not None else getattr(defaults, f)
        for f in ("steps", "batch_size", "lr", "train_grid")
    }
    if args.data != "synthetic" and args.train_grid is None:  # shards carry the host's grid: train on it
        chosen["train_grid"] = None
    return TrainConfig(
        **chosen | {"train_grid": tuple(chosen["train_grid"]) if chosen["train_grid"] else None},
        out=args.out,
        data=args.data,
        seed=args.seed,
        workers=args.workers,
        log_path=args.log,
        save_every=args.save_every,
        plan_weight=args.plan_weight,
    )


def main(argv: list[str] | None = None) -> None:
    example = "Example (the shipped weights' run): plans-train --preset wote --out runs/wote"
    parser = argparse.ArgumentParser(
        prog="plans-train", description=__doc__, epilog=example, formatter_class=HelpFormatter
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), required=True, help="the preset to train")
    parser.add_argument("--out", type=Path, required=True, help="directory for <preset>.safetensors and .json")
    parser.add_argument("--steps", type=int, help=f"AdamW steps (default: {preset_defaults('steps')})")
    parser.add_argument("--batch-size", type=int, help=f"samples per step (default: {preset_defaults('batch_size')})")
    parser.add_argument("--lr", type=float, help=f"learning rate (default: {preset_defaults('lr')})")
    parser.add_argument(
        "--train-grid",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help=f"train on this grid of the same extent, save for the preset's (default: {preset_defaults('train_grid')})",
    )
    parser.add_argument("--data", default="synthetic", help="'synthetic' or a directory of .npz shards")
    parser.add_argument("--seed", type=int, default=0, help="seeds the weights and the synthetic batches")
    parser.add_argument("--workers", type=int, default=1, help="data-generating processes for --data synthetic")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="config override, e.g. use_gate=false (repeatable)",
    )
    parser.add_argument(
        "--plan-weight", type=float, default=1.0, help="weight of the planning loss against the cost BCE"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1 avoids spinning threads on a shared machine)"
    )
    parser.add_argument("--save-every", type=int, default=0, help="also checkpoint every N steps (0: only at the end)")
    parser.add_argument("--log", type=Path, help="JSON-lines training log (default OUT/<preset>_train_log.jsonl)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg, run = preset_config(parser, args.preset, args.set), run_config(args)
    path = train(cfg, run)
    print(f"wrote {path}, {path.with_suffix('.json')} and the log {run.log_file(cfg)}")


if __name__ == "__main__":
    main()
