"""Print the pinned dependencies the serving image needs: pyproject's, less the training-only ones."""

from __future__ import annotations

import argparse
import re
import tomllib
from pathlib import Path

# Needed to train and export, never by service/ (it never imports torch); the export stage has them.
TRAINING_ONLY = ("torch", "onnxscript", "matplotlib", "tqdm")


def requirement_name(requirement: str) -> str:
    """The normalised distribution name of a PEP 508 requirement string."""
    return re.split(r"[\s\[<>=!~;@]", requirement.strip(), maxsplit=1)[0].lower().replace("_", "-")


def dependencies(pyproject: Path) -> list[str]:
    """`project.dependencies` of `pyproject`, as written there."""
    return tomllib.loads(pyproject.read_text())["project"]["dependencies"]


def runtime_requirements(pyproject: Path) -> list[str]:
    """The dependencies without the TRAINING_ONLY distributions."""
    return [d for d in dependencies(pyproject) if requirement_name(d) not in TRAINING_ONLY]


def select(pyproject: Path, names: list[str]) -> list[str]:
    """The pinned requirements of the named distributions (the export stage takes torch from its own index)."""
    wanted = {n.lower() for n in names}
    found = [d for d in dependencies(pyproject) if requirement_name(d) in wanted]
    if len(found) != len(wanted):
        raise SystemExit(f"pyproject.toml pins {found}, asked for {sorted(wanted)}")
    return found


def main(argv: list[str] | None = None) -> None:
    """`runtime_requirements.py PYPROJECT [NAME ...]`: the runtime set, or only the named pins."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("pyproject", type=Path, help="the pyproject.toml to read")
    parser.add_argument("names", nargs="*", default=[], help="print only these distributions' pins")
    args = parser.parse_args(argv)
    print("\n".join(select(args.pyproject, args.names) if args.names else runtime_requirements(args.pyproject)))


if __name__ == "__main__":
    main()
