"""What the `plans*` command lines share: a --help that shows each option's default, and how a FIELD=VALUE flag
reads its value. Torch-free, so that `plans-serve` (the service never imports torch) uses it too."""

from __future__ import annotations

import argparse
import json


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring as written (its line breaks kept) and `(default: X)` after each option's help.

    An option whose default is None has no fixed default (a preset's value, or a setting from the environment):
    its help says what applies, and `(default: None)` would only mislead, so it is left out."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def parse_value(text: str) -> object:
    """A FIELD=VALUE flag's value: JSON if it parses (numbers, true/false, lists), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
