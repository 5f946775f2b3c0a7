"""What the `plans-bench` subcommands share: the subcommand record, the list and `--service-env` parsers,
and the options several subcommands take, each declared once here (`add_shared`)."""

from __future__ import annotations

import argparse
import importlib
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any


@dataclass(frozen=True)
class Subcommand:
    """One `plans-bench` subcommand. Its module has `add_arguments(parser)` and `main(args, command)`; it is
    imported only to run or to describe that subcommand, so `plans-bench targets` never imports torch."""

    name: str
    help: str
    module: str

    def load(self) -> ModuleType:
        return importlib.import_module(self.module)


def ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


def names(text: str) -> tuple[str, ...]:
    return tuple(text.split(","))


def env_pairs(pairs: list[str]) -> dict[str, str]:
    """KEY=VALUE service settings (`PLANS_*`)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.startswith("PLANS_"):
            raise SystemExit(f"--service-env: expected PLANS_NAME=VALUE, got {pair!r}")
        out[key] = value
    return out


SHARED: dict[str, tuple[str, dict[str, Any]]] = {
    "out": ("--out", {"type": Path, "default": Path("bench/results"), "help": "where the JSON, tables and PNGs go"}),
    "tiny": ("--tiny", {"action": "store_true", "help": "tiny configs (smoke runs), not the contract's shapes"}),
    "name": ("--name", {"help": "base name of the result files"}),
    "preset": ("--preset", {"default": "wote", "help": "the preset whose graph is served"}),
    "service_env": (
        "--service-env",
        {
            "action": "append",
            "default": [],
            "metavar": "PLANS_X=V",
            "help": "a setting of the service under test (repeatable)",
        },
    ),
    "threads": (
        "--threads",
        {
            "type": int,
            "default": 0,
            "help": "intra-op threads of every ORT session, in process and in the service (0: ORT's default)",
        },
    ),
}


def add_shared(parser: argparse.ArgumentParser, *keys: str, **defaults: Any) -> None:
    """Add the shared options `keys` (of SHARED), with a subcommand's own default where it passes one."""
    for key in keys:
        flag, kwargs = SHARED[key]
        parser.add_argument(flag, **(kwargs | ({"default": defaults[key]} if key in defaults else {})))


def add_results(parser: argparse.ArgumentParser, name: str, **defaults: Any) -> None:
    """--out, --tiny and --name, which every subcommand takes; `name` is the result files' default base name."""
    add_shared(parser, "out", "tiny", "name", **({"name": name} | defaults))


def results(args: argparse.Namespace, command: tuple[str, ...]) -> dict[str, Any]:
    """The Options fields that add_results' options and the command line fill, the same in every subcommand."""
    return {"tiny": args.tiny, "out": args.out, "name": args.name, "command": command}


def print_markdown(args: argparse.Namespace) -> None:
    """What a subcommand prints last: the markdown it wrote."""
    print((args.out / f"{args.name}.md").read_text())
