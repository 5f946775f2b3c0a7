"""`plans-bench latency | load | perf | peers | profile | soak | checks`: measure, print the table, write JSON +
markdown + PNG to --out; `plans-bench targets`: the headline (each target's measured ratio) from the latest results, as
out/README.md."""

from __future__ import annotations

import argparse
import sys

from bench.cli import Subcommand

SUBCOMMANDS = (
    Subcommand("latency", "per-call latency of every path, per preset and batch", "bench.latency"),
    Subcommand("load", "throughput and tail latency under load, batching on and off", "bench.load"),
    Subcommand("perf", "NVIDIA's perf_analyzer on HTTP, gRPC and shared memory, beside wrk's bytes", "bench.perf"),
    Subcommand("peers", "this service against KServe, LitServe and Triton, same graph and load", "bench.peers.compare"),
    Subcommand("profile", "py-spy profile of the server under sequential B=1 requests", "bench.profile"),
    Subcommand("soak", "N clients for minutes: throughput, p99, errors and the server's RSS over time", "bench.soak"),
    Subcommand(
        "breakdown",
        "one B=1 request's time stage by stage, from the server's spans and client stamps",
        "bench.breakdown",
    ),
    Subcommand("priority", "a priority-1 probe's p99 while priority-2 traffic saturates", "bench.priority"),
    Subcommand("checks", "what each defence of issue 14 costs a valid request, timed in process", "bench.checks"),
    Subcommand("targets", "the headline: each target's measured ratio, from the latest results", "bench.targets"),
)


def parser(only: str | None = None) -> argparse.ArgumentParser:
    """Every subcommand, with the arguments of `only` (None: of all; any other name: of none, for the top-level
    help): a subcommand's module, and what it imports, loads only when that subcommand is asked for."""
    p = argparse.ArgumentParser(prog="plans-bench", description=__doc__)
    sub = p.add_subparsers(dest="bench", required=True)
    for cmd in SUBCOMMANDS:
        sp = sub.add_parser(
            cmd.name, help=cmd.help, description=cmd.help, formatter_class=argparse.ArgumentDefaultsHelpFormatter
        )
        if only in (None, cmd.name):
            cmd.load().add_arguments(sp)
    return p


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = parser(argv[0] if argv else "").parse_args(argv)
    next(c for c in SUBCOMMANDS if c.name == args.bench).load().main(args, tuple(argv))


if __name__ == "__main__":
    main()
