"""`plans-bench latency | load | peers | soak`: measure, print the table, write JSON + markdown + PNG to --out;
`plans-bench targets`: the headline (each target's measured ratio) from the latest results, as out/README.md."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.timing import Budget


def ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


def env_pairs(pairs: list[str]) -> dict[str, str]:
    """KEY=VALUE service settings (`PLANS_*`)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.startswith("PLANS_"):
            raise SystemExit(f"--service-env: expected PLANS_NAME=VALUE, got {pair!r}")
        out[key] = value
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plans-bench", description=__doc__)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", type=Path, default=Path("bench/results"), help="where the JSON, tables and PNGs go")
    common.add_argument("--tiny", action="store_true", help="tiny configs (smoke runs), not the contract's shapes")
    common.add_argument("--name", help="base name of the result files (default: the benchmark's name)")
    sub = p.add_subparsers(dest="bench", required=True)

    lat = sub.add_parser("latency", parents=[common], help="per-call latency of every path, per preset and batch")
    lat.add_argument("--presets", default="wote,resworld")
    lat.add_argument("--batches", type=ints, default=(1, 4, 16))
    lat.add_argument("--transports", default="msgpack,msgpack-fp16,shm,shm-copy,json,v2", help="service wire formats (see bench.wire.TRANSPORTS)")
    lat.add_argument("--iters", type=int, default=200, help="at most this many timed calls per cell")
    lat.add_argument("--seconds", type=float, default=5.0, help="at most this long per cell (at least 3 calls)")
    lat.add_argument("--max-request-mb", type=float, default=700.0)
    lat.add_argument("--service-env", action="append", default=[], metavar="PLANS_X=V")
    lat.add_argument("--threads", type=int, default=0, help="intra-op threads of every ORT session, in process and in the service (0: ORT's default)")

    load = sub.add_parser("load", parents=[common], help="throughput and tail latency under load, batching on and off")
    load.add_argument("--preset", default="wote")
    load.add_argument("--concurrency", type=ints, default=(1, 4, 16, 64))
    load.add_argument("--rate-fractions", type=floats, default=(0.25, 0.5, 0.75, 0.9), help="open-loop rates, of the closed-loop peak")
    load.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    load.add_argument("--transport", default="msgpack", choices=("msgpack", "json", "v2"))
    load.add_argument("--max-batch-size", type=int, default=16, help="PLANS_MAX_BATCH_SIZE with batching on (off is 1)")
    load.add_argument("--service-env", action="append", default=[], metavar="PLANS_X=V")

    peers = sub.add_parser("peers", parents=[common], help="this service against KServe and LitServe, same graph and load")
    peers.add_argument("--preset", default="wote")
    peers.add_argument("--peers", default="kserve,litserve")
    peers.add_argument("--concurrency", type=ints, default=(1, 16, 64))
    peers.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    peers.add_argument("--max-batch-size", type=int, default=16)
    peers.add_argument("--batch-timeout-ms", type=float, default=2.0)
    prof = sub.add_parser("profile", parents=[common], help="py-spy profile of the server under sequential B=1 requests")
    prof.add_argument("--preset", default="wote")
    prof.add_argument("--transport", default="msgpack", help="see bench.wire.TRANSPORTS")
    prof.add_argument("--seconds", type=float, default=10.0)
    prof.add_argument("--service-env", action="append", default=[], metavar="PLANS_X=V")

    soak = sub.add_parser("soak", parents=[common], help="N clients for minutes: throughput, p99, errors and the server's RSS over time")
    soak.add_argument("--preset", default="wote")
    soak.add_argument("--connections", type=int, default=32)
    soak.add_argument("--duration", type=float, default=300.0, help="seconds in all")
    soak.add_argument("--slice", type=float, default=10.0, help="seconds per wrk run (one row of the table)")
    soak.add_argument("--transport", default="msgpack", choices=("msgpack", "json", "v2"))
    soak.add_argument("--service-env", action="append", default=[], metavar="PLANS_X=V")

    sub.add_parser("targets", parents=[common], help="the headline: each target's measured ratio, from the latest results")
    return p


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = parser().parse_args(argv)
    command = tuple(argv)
    if args.bench == "latency":
        from bench import latency

        opts = latency.Options(presets=tuple(args.presets.split(",")), batches=args.batches, transports=tuple(args.transports.split(",")),
                               budget=Budget(iters=args.iters, seconds=args.seconds), tiny=args.tiny, max_request_mb=args.max_request_mb,
                               service_env=env_pairs(args.service_env), out=args.out, command=command, name=args.name or "latency",
                               threads=args.threads)
        latency.run(opts)
        print((args.out / f"{opts.name}.md").read_text())
    elif args.bench == "load":
        from bench import load

        opts = load.Options(preset=args.preset, concurrency=args.concurrency, rate_fractions=args.rate_fractions, duration_s=args.duration,
                            transport=args.transport, batching={"on": args.max_batch_size, "off": 1}, service_env=env_pairs(args.service_env),
                            tiny=args.tiny, out=args.out, command=command, name=args.name or "load")
        load.run(opts)
        print((args.out / f"{opts.name}.md").read_text())
    elif args.bench == "profile":
        from bench import profile

        opts = profile.Options(preset=args.preset, transport=args.transport, seconds=args.seconds, service_env=env_pairs(args.service_env),
                               tiny=args.tiny, out=args.out, command=command, name=args.name or "profile")
        profile.run(opts)
        print((args.out / f"{opts.name}.md").read_text())
    elif args.bench == "soak":
        from bench import soak

        out = args.out if args.out != Path("bench/results") else soak.Options.out
        opts = soak.Options(preset=args.preset, connections=args.connections, duration_s=args.duration, slice_s=args.slice, transport=args.transport,
                            service_env=env_pairs(args.service_env), tiny=args.tiny, out=out, command=command, name=args.name or "soak")
        result = soak.run(opts)
        print((out / f"{opts.name}.md").read_text())
        if not result["passed"]:
            raise SystemExit(1)
    elif args.bench == "targets":
        from bench import targets

        print(targets.write(args.out))
    else:
        from bench.peers import compare

        opts = compare.Options(preset=args.preset, peers=tuple(args.peers.split(",")), concurrency=args.concurrency, duration_s=args.duration,
                               max_batch_size=args.max_batch_size, batch_timeout_ms=args.batch_timeout_ms, tiny=args.tiny, out=args.out, command=command,
                               name=args.name or "peers")
        compare.run(opts)
        print((args.out / f"{opts.name}.md").read_text())


if __name__ == "__main__":
    main()
