"""Every `plans*` command line: its --help shows each option's default, a missing argument is a usage line (no
traceback), plans-train's defaults are the shipped weights' commands, a missing --variant checkpoint is one line."""

from __future__ import annotations

import argparse
import importlib
import re
import tomllib
from pathlib import Path

import pytest

import model.train
from model.evaluate import main as eval_main

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
# (script, subcommand); bare `plans` has no option with a default (it prints the presets)
COMMANDS = [
    ("plans", ["example"]),
    ("plans-train", []),
    ("plans-eval", []),
    ("plans-export", []),
    ("plans-analyze", []),
    ("plans-serve", []),
]


def entry_point(script: str):
    """The function pyproject.toml installs as `script`."""
    module, _, function = SCRIPTS[script].partition(":")
    return getattr(importlib.import_module(module), function)


def flat(text: str) -> str:
    return " ".join(text.split())  # --help wraps lines wherever the terminal width says


@pytest.mark.parametrize(("script", "args"), COMMANDS)
def test_help_shows_every_fixed_default_of_the_parser(monkeypatch, capsys, script, args):
    shown: list[argparse.ArgumentParser] = []
    print_help = argparse.ArgumentParser.print_help
    monkeypatch.setattr(
        argparse.ArgumentParser, "print_help", lambda self, file=None: (shown.append(self), print_help(self, file))
    )
    with pytest.raises(SystemExit) as exit_:
        entry_point(script)([*args, "--help"])
    assert exit_.value.code == 0
    text = flat(capsys.readouterr().out)
    actions = [a for a in shown[-1]._actions if a.help is not argparse.SUPPRESS and a.default is not argparse.SUPPRESS]
    fixed = [a for a in actions if a.default is not None]  # None: the help says what applies (a preset's, an env var)
    for action in fixed:  # the parser's own default, as --help must print it
        assert flat(f"(default: {action.default})") in text, (action.dest, action.default)


@pytest.mark.parametrize(("script", "args"), [c for c in COMMANDS if c[0] != "plans-serve"])  # serve: none required
def test_a_missing_argument_is_a_usage_line_not_a_traceback(capsys, script, args):
    with pytest.raises(SystemExit) as exit_:
        entry_point(script)(args)
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert err.startswith("usage: ") and "Traceback" not in err
    assert re.search(r"^\S+( example)?: error: the following arguments are required: ", err, re.M)


def shipped_train_command(preset: str) -> list[str]:
    """The first full `plans-train --preset P --steps N ... --out DIR` line of docs/world.md: the shipped run."""
    text = (ROOT / "docs" / "world.md").read_text()
    line = re.search(rf"^plans-train (--preset {preset} --steps \d+ .*--out DIR)$", text, re.M)
    assert line, f"docs/world.md shows no shipped plans-train command for {preset}"
    return line[1].split()


@pytest.mark.parametrize("preset", ["wote", "resworld"])
def test_train_defaults_are_the_shipped_weights_command(monkeypatch, tmp_path, preset):
    runs = []
    monkeypatch.setattr(model.train, "train", lambda cfg, run: runs.append(run) or tmp_path / f"{preset}.safetensors")
    shipped = [tmp_path if a == "DIR" else a for a in shipped_train_command(preset)]
    model.train.main(list(map(str, shipped)))
    model.train.main(["--preset", preset, "--out", str(tmp_path)])
    assert runs[0] == runs[1]  # every flag the docs give for the shipped weights is the default


def test_train_refuses_an_unknown_config_field_with_a_usage_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        model.train.main(["--preset", "wote", "--out", "x", "--set", "use_gates=false"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "--set 'use_gates=false'" in err and "num_anchors" in err


def test_eval_with_a_missing_variant_checkpoint_is_one_line_naming_what_to_train(tmp_path):
    missing = tmp_path / "prior_only" / "resworld.safetensors"
    with pytest.raises(SystemExit) as exit_:
        eval_main(
            [
                "--checkpoint",
                str(ROOT / "weights" / "resworld.safetensors"),
                "--out",
                str(tmp_path),
                "--variant",
                f"prior only={missing}",
            ]
        )
    message = exit_.value.code
    assert isinstance(message, str) and "\n" not in message
    assert str(missing) in message and "plans-train --preset resworld" in message and "use_prior" in message
