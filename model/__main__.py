"""`plans`: print the presets, their parameter counts and one forward pass of every graph;
`plans example PRESET --out FILE`: write the request of a held-out synthetic scene for the service.

Examples:
  plans
  plans example wote --scene 8 --bev-dtype float16 --out examples/wote.msgpack
  plans example resworld --bev-dtype float16 --out /tmp/resworld.msgpack"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from model.checkpoint import load_checkpoint
from model.cli import HelpFormatter, parse_value
from model.config import PRESETS, PlanSConfig
from model.contract import SOURCE_GRAPHS
from model.examples import (
    JSON,
    MSGPACK,
    REQUEST_PARAMETERS,
    answer,
    as_sent,
    example_inputs,
    request_body,
    scene_arrays,
)
from model.manifest import sha256_file
from model.presets import PlanS, preset_for

FORMATS = {"msgpack": MSGPACK, "json": JSON}


def count_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def summarize(cfg: PlanSConfig, batch: int = 2) -> None:
    model = PlanS(cfg).eval()
    print(f"[{cfg.name}] grid {cfg.grid_h}x{cfg.grid_w}, C={cfg.bev_channels}, d_s={cfg.style_dim}, T={cfg.horizon}")
    print(f"  trainable parameters: {count_params(model) / 1e6:.3f} M in all")
    for part, module in preset_for(cfg).parts(model).items():
        print(f"    {part:30s} {count_params(module) / 1e6:.3f} M")
    for name, graph in model.graphs.items():
        inputs = example_inputs(cfg, name, batch=batch)
        with torch.no_grad():
            out = graph(**inputs)
        fields = out._asdict() if hasattr(out, "_asdict") else {"style": out}
        print(f"  {name:9s} {count_params(graph) / 1e6:.3f} M  { ({k: tuple(v.shape) for k, v in fields.items()}) }")


def answer_path(out: Path) -> Path:
    """Where `--answer` writes: beside the request, `wote.msgpack` -> `wote.answer.json`."""
    return out.with_name(f"{out.stem}.answer.json")


def request_parameters(parser: argparse.ArgumentParser, items: list[str]) -> dict[str, object]:
    """--param NAME=VALUE items -> request parameters (the server checks names and values)."""
    found = {}
    for item in items:
        name, eq, text = item.partition("=")
        if not eq or not name:
            parser.error(f"--param {item!r}: expected NAME=VALUE, e.g. lambda=2 or output_format=list")
        found[name] = parse_value(text)
    return found


def answer_model(parser: argparse.ArgumentParser, args: argparse.Namespace) -> PlanS | None:
    """The --answer checkpoint, checked against the example's preset (None without --answer)."""
    if args.answer is None:
        return None
    if not args.answer.is_file():
        parser.error(f"--answer {args.answer}: no such checkpoint (shipped: weights/<preset>.safetensors)")
    model = load_checkpoint(args.answer)
    if model.cfg.name != args.preset:
        parser.error(f"--answer {args.answer}: a {model.cfg.name} checkpoint, but the example is {args.preset}")
    return model


def write_example(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The scene's request in the chosen format and, with --answer, the checkpoint's answer to it beside it."""
    if args.scene < 0 or args.seed < 0:
        parser.error(f"--scene and --seed: expected integers >= 0, got {args.scene} and {args.seed}")
    model = answer_model(parser, args)
    cfg = model.cfg if model is not None else PRESETS[args.preset]()
    parameters = REQUEST_PARAMETERS | request_parameters(parser, args.param)
    graph = model.graphs[SOURCE_GRAPHS[cfg.name][parameters["cost_source"]]] if model is not None else None
    if graph is not None and "lam" in graph.input_names and "lambda" not in parameters:
        parameters["lambda"] = graph.default_lambda  # the checkpoint's validated lambda, spelt out in the request
    arrays = as_sent(scene_arrays(cfg, args.scene, args.seed), args.bev_dtype)
    body = request_body(arrays, parameters, FORMATS[args.format])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(body)
    print(
        f"wrote {args.out} ({len(body) / 1024:.0f} KiB, {args.format}): held-out {cfg.name} scene {args.scene}, "
        f"inputs {', '.join(arrays)}"
    )
    if model is not None:
        request = {
            "preset": cfg.name,
            "scene": args.scene,
            "seed": args.seed,
            "format": args.format,
            "bev_dtype": args.bev_dtype,
            "parameters": parameters,
        }
        record = {
            "request": request,
            "checkpoint": str(args.answer),
            "checkpoint_sha256": sha256_file(args.answer),
            "outputs": answer(model, arrays, parameters),
        }
        path = answer_path(args.out)
        path.write_text(json.dumps(record) + "\n")
        print(f"wrote {path}: the answer of {args.answer}")


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="plans", description=__doc__, formatter_class=HelpFormatter)
    top.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        action="append",
        help="summarize this preset only (repeatable; default: every preset)",
    )
    commands = top.add_subparsers(dest="command", title="commands")
    ex = commands.add_parser(
        "example",
        help="write the v1 request of a held-out synthetic scene",
        description=__doc__,
        formatter_class=HelpFormatter,
    )
    ex.add_argument("preset", choices=sorted(PRESETS), help="the model the request is for")
    ex.add_argument("--out", type=Path, required=True, help="the request file to write")
    ex.add_argument("--scene", type=int, default=0, help="which held-out scene (plans-eval's at --batch-size 1)")
    ex.add_argument("--seed", type=int, default=0, help="plans-eval's --seed of the held-out scenes")
    ex.add_argument("--format", choices=sorted(FORMATS), default="msgpack", help="the body's format")
    ex.add_argument(
        "--bev-dtype",
        choices=("float32", "float16"),
        default="float32",
        help="float16 halves the request; the server widens it to float32",
    )
    ex.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a request parameter (repeatable), JSON values: lambda=2, 'outputs=[\"best_anchor\"]'",
    )
    ex.add_argument(
        "--answer",
        type=Path,
        metavar="CKPT",
        help="also write this checkpoint's answer (torch) beside the request, as <out stem>.answer.json",
    )
    return top


def main(argv: list[str] | None = None) -> None:
    p = parser()
    args = p.parse_args(argv)
    if args.command == "example":
        write_example(p, args)
        return
    for name in args.preset or list(PRESETS):
        summarize(PRESETS[name]())


if __name__ == "__main__":
    main()
