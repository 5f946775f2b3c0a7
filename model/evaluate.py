"""`plans-eval`: evaluate a checkpoint on held-out synthetic scenes and write report.json, report.md and figures.
Every number here is measured in the synthetic world of model.world, not on nuScenes or NAVSIM.
The work is in model.eval: metrics, loop, figures, report."""

from __future__ import annotations

import argparse
from pathlib import Path

from model.checkpoint import load_checkpoint
from model.cli import HelpFormatter
from model.eval.report import markdown, write_report
from model.world.expert import REGIMES

TRAIN_MODEL = "plans-train --preset PRESET --out DIR"
# a variant trained like for like: the shipped settings (1000 steps, batch 4, 50 x 50) with its switches
TRAIN_VARIANT = "plans-train --preset resworld --set use_prior=BOOL --set use_gate=BOOL --out DIR"


def checkpoint_file(flag: str, path: Path, train: str) -> Path:
    """`path` if it is a file, else exit with one line naming the flag and the plans-train run that makes it."""
    if not path.is_file():
        raise SystemExit(f"plans-eval: {flag}: no checkpoint {path}; train it with {train} (docs/world.md)")
    return path


def variant_files(parser: argparse.ArgumentParser, items: list[str]) -> dict[str, Path]:
    """--variant NAME=CKPT items -> {name: checkpoint}, each checked."""
    found = {}
    for item in items:
        name, eq, path = item.partition("=")
        if not eq or not name:
            parser.error(f"--variant {item!r}: expected NAME=CKPT, e.g. 'prior only=runs/prior/resworld.safetensors'")
        found[name] = checkpoint_file(f"--variant {item!r}", Path(path), TRAIN_VARIANT)
    return found


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    parser = argparse.ArgumentParser(prog="plans-eval", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="the .safetensors checkpoint to evaluate")
    parser.add_argument("--out", type=Path, required=True, help="directory for the report and figures")
    parser.add_argument("--scenes", type=int, default=200, help="held-out scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the held-out scenes")
    parser.add_argument("--batch-size", type=int, default=8, help="scenes per batch (part of each scene's seed)")
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=CKPT",
        help="resworld: a variant trained as long as the main model, e.g. 'neither=runs/neither/resworld.safetensors'"
        " ('neither' also gives the paired difference both - neither and its goal)",
    )
    parser.add_argument(
        "--regime",
        choices=tuple(REGIMES),
        default="stress",
        help="the world's regime: stress (host blind to obstacles in 60%% of scenes) or navsim (12%%)",
    )
    parser.add_argument(
        "--grid", type=int, nargs=2, metavar=("H", "W"), help="evaluate at another grid of the same extent"
    )
    args = parser.parse_args(argv)
    grid = {"grid_h": args.grid[0], "grid_w": args.grid[1]} if args.grid else {}
    model = load_checkpoint(checkpoint_file("--checkpoint", args.checkpoint, TRAIN_MODEL), **grid)
    variants = {name: load_checkpoint(path, **grid) for name, path in variant_files(parser, args.variant).items()}
    report, written = write_report(
        model, args.out, args.scenes, args.seed, args.batch_size, variants, args.checkpoint, args.regime
    )
    print(markdown(report))
    print(f"wrote {', '.join(str(p) for p in written)} and the planning figure into {args.out}")


if __name__ == "__main__":
    main()
