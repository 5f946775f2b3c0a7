"""`python -m model.eval.seeds`: list the training seeds of one configuration under `seeds` in a report.json.
Each seed is its own checkpoint, calibrated and evaluated on the same test scenes; the report names which seed
its own weights are. Intervals over seeds are Student-t intervals of the mean (a bootstrap over 2-3 runs is
meaningless); the per-seed figures keep their own bootstrap intervals over scenes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.eval.report import markdown

SEED_METRICS = ("score", "collision", "progress_m")
T_975 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571}  # Student-t quantile 0.975 by number of runs


def t_interval(values: list[float]) -> dict[str, float]:
    """Mean of runs with its 95% Student-t interval (nan bounds for one run)."""
    x = np.asarray(values, dtype=np.float64)
    half = T_975[len(x)] * x.std(ddof=1) / np.sqrt(len(x)) if len(x) in T_975 else np.nan
    return {"value": float(x.mean()), "lo": float(x.mean() - half), "hi": float(x.mean() + half), "runs": len(x)}


def seed_summary(reports: dict[str, dict], shipped: str, metrics: tuple[str, ...] = SEED_METRICS) -> dict:
    """Per run its headline figures (selection -> metric -> value [interval over scenes]); over runs the mean
    with its t interval. `shipped` names the run whose weights are the shipped ones."""
    first = next(iter(reports.values()))["headline"]
    selections = [s for s in first if all(s in r["headline"] for r in reports.values())]  # those every run has
    runs = {
        name: {
            "checkpoint": r.get("checkpoint", {}),
            "calibration": r.get("calibration", {}),
            "headline": {s: {m: r["headline"][s][m] for m in metrics} for s in selections},
        }
        for name, r in reports.items()
    }
    over = {
        s: {m: t_interval([r["headline"][s][m]["value"] for r in reports.values()]) for m in metrics}
        for s in selections
    }
    return {"shipped": shipped, "runs": runs, "over_seeds": over}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--report", type=Path, required=True, help="report.json to add `seeds` to (its run first)")
    parser.add_argument("--name", required=True, help="the seed name of --report's own run, e.g. 'seed 0'")
    parser.add_argument("--seed", action="append", default=[], metavar="NAME=REPORT", help="another seed's report")
    parser.add_argument(
        "--metric",
        action="append",
        metavar="NAME",
        help=f"a headline metric to list (default: {', '.join(SEED_METRICS)})",
    )
    args = parser.parse_args(argv)
    report = json.loads(args.report.read_text())
    others = {name: json.loads(Path(path).read_text()) for name, path in (s.split("=", 1) for s in args.seed)}
    report["seeds"] = seed_summary({args.name: report, **others}, args.name, tuple(args.metric or SEED_METRICS))
    args.report.write_text(json.dumps(report, indent=2) + "\n")
    args.report.with_suffix(".md").write_text(markdown(report))
    print(f"wrote {args.report} and {args.report.with_suffix('.md')}")


if __name__ == "__main__":
    main()
