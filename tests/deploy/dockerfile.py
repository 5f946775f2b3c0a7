"""A small reader of our Dockerfile: its instructions by stage, continuation lines joined."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"


@dataclass(frozen=True)
class Instruction:
    """One instruction: its stage name, keyword, argument text and first line number."""

    stage: str
    keyword: str
    args: str
    line: int

    def exec_form(self) -> list[str]:
        """The JSON array of an exec-form ENTRYPOINT/CMD (or of HEALTHCHECK's CMD)."""
        return json.loads(self.args[self.args.index("[") :])


def instructions(path: Path = DOCKERFILE) -> list[Instruction]:
    """Every instruction in order; comment lines (also inside continuations) are skipped."""
    out, stage, buf, start = [], "", [], 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if not buf:
            start = n
        buf.append(line.removesuffix("\\").strip())
        if line.endswith("\\"):
            continue
        keyword, _, args = " ".join(buf).partition(" ")
        buf = []
        if keyword.upper() == "FROM":
            stage = args.split(" AS ")[-1].strip() if " AS " in args else args
        out.append(Instruction(stage, keyword.upper(), args.strip(), start))
    return out


def stage(name: str) -> list[Instruction]:
    return [i for i in instructions() if i.stage == name]


def build_args() -> dict[str, str]:
    """ARG defaults, global and per stage (names are unique in our Dockerfile)."""
    return dict(i.args.split("=", 1) for i in instructions() if i.keyword == "ARG" and "=" in i.args)


def env(stage_name: str, args: dict[str, str] | None = None) -> dict[str, str]:
    """ENV of a stage and of the stages it is built FROM, ${ARG}s resolved (`args` as --build-arg)."""
    chain, name = [], stage_name
    while name:
        chain.insert(0, name)
        first = stage(name)[0].args.split(" AS ")[0].strip()
        name = first if first in {i.stage for i in instructions()} else ""
    values = build_args() | (args or {})
    result: dict[str, str] = {}
    for name in chain:
        for i in stage(name):
            if i.keyword == "ENV":
                for key, value in re.findall(r"(\w+)=(\S+)", i.args):
                    result[key] = re.sub(r"\$\{?(\w+)\}?", lambda m: result.get(m[1], values.get(m[1], m[0])), value)
    return result


def copy_sources() -> list[str]:
    """The build-context sources of every COPY (not those copied from another stage)."""
    srcs = []
    for i in instructions():
        if i.keyword == "COPY" and "--from=" not in i.args:
            srcs += i.args.split()[:-1]
    return srcs
