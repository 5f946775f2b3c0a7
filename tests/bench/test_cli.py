"""`plans-bench`: each subcommand's command line builds the options its module's own dataclass defaults
describe, bad input names the option, and a subcommand imports only what it needs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench import __main__ as entry
from bench import cli

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("cmd", [c for c in entry.SUBCOMMANDS if c.name != "targets"], ids=lambda c: c.name)
def test_defaults_on_the_command_line_equal_the_options_dataclass_defaults(cmd, monkeypatch):
    module = cmd.load()
    seen = []
    monkeypatch.setattr(module, "run", lambda opts: seen.append(opts) or {"passed": True})
    monkeypatch.setattr(cli, "print_markdown", lambda args: None)
    entry.main([cmd.name])
    assert vars(seen[0]) == vars(module.Options(command=(cmd.name,)))  # the reference: the dataclass's own defaults


def test_given_options_reach_the_options_parsed(monkeypatch):
    from bench.peers import compare

    seen = []
    monkeypatch.setattr(compare, "run", lambda opts: seen.append(opts))
    monkeypatch.setattr(cli, "print_markdown", lambda args: None)
    argv = ["peers", "--peers", "triton", "--concurrency", "2,8", "--threads", "3", "--batch-timeout-ms", "0.5"]
    entry.main(argv)
    opts = seen[0]
    assert (opts.peers, opts.concurrency, opts.threads, opts.batch_timeout_ms) == (("triton",), (2, 8), 3, 0.5)
    assert opts.command == tuple(argv) and opts.name == "peers"


def test_a_bad_service_env_pair_exits_naming_the_option_and_the_form_expected():
    with pytest.raises(SystemExit, match=r"--service-env: expected PLANS_NAME=VALUE, got 'THREADS=2'"):
        cli.env_pairs(["PLANS_THREADS=2", "THREADS=2"])


def test_every_subcommand_declares_each_shared_option_with_the_one_definition():
    p = entry.parser()
    subs = next(a for a in p._actions if a.dest == "bench").choices
    for name, sub in subs.items():
        for key, (flag, kwargs) in cli.SHARED.items():
            action = next((a for a in sub._actions if flag in a.option_strings), None)
            if action is not None and key != "name":  # --name's default is the subcommand's own
                assert action.help == kwargs["help"], (name, flag)


def test_targets_runs_without_importing_torch_or_onnxruntime(tmp_path):
    code = (
        "import sys; from bench.__main__ import main; main(['targets', '--out', sys.argv[1]]); "
        "assert not {'torch', 'onnxruntime'} & set(sys.modules), sorted(sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "README.md").read_text().startswith("# Benchmark results")
