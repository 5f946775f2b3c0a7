"""`python -m model.eval.ablations`: one table of the wote ablations (issue 16 item 4) beside the shipped run.
Each ablation is the shipped command with one `--set` switch, trained at seed 0, calibrated and evaluated on the
same test scenes; its report.json sits in DIR/<name>/. The table takes every figure from the reports as they are
(learned at its own validation lambda), with the report's 95% bootstrap interval over scenes where it has one;
the shipped configuration's spread over training seeds (report.json `seeds`) says how large a difference is
noise."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.eval.report import _table
from model.metrics.stats import fmt

# directory name -> (the plans-train switch, what it takes away), in the order of the table
ABLATIONS = {
    "style_free": ("--set cost_target=style_free", "the paper's target: neutral margin, Gaussian-smoothed (1 m)"),
    "host_noisy": ("--set host_future=noisy", "host occupancy: velocity error 1 m/s per axis, 15% agents missed"),
    "host_lagged": ("--set host_future=lagged", "host occupancy: the present boxes in every future slot"),
    "no_film": ("--set use_film=false", "decoder without dual AdaFiLM (no ego or style modulation)"),
    "no_cost_loss": ("--set cost_loss_weight=0", "planning loss only (no cost BCE)"),
    "no_style": ("--set use_style=false", "style code always neutral (training and evaluation)"),
}
SELECTION = "learned"  # the source every ablation changes; residual is in each run's own report
COLUMNS = ("score", "collision", "progress_m")


def row(name: str, switch: str, report: dict) -> list[str]:
    """One run's figures: the learned selection's headline with intervals, style ordering, drivability change,
    the learned map's dynamic AUROC, and the learned source's validation lambda."""
    head = report["headline"][SELECTION]
    lam = report.get("calibration", {}).get(SELECTION, {}).get("default_lambda")
    style = report["style"]
    return [
        name,
        switch,
        f"{lam:g}" if lam is not None else "-",
        *(fmt(head[c], 1 if c == "progress_m" else 3) for c in COLUMNS),
        f"{style['ordered_share']:.3f}",
        f"{style['drivability_change_mean']:.3f}",
        f"{report['maps'][SELECTION]['dynamic']['auroc']:.3f}",
    ]


def seed_row(shipped: dict) -> list[str] | None:
    """The shipped configuration's mean over training seeds [95% t interval], if the report lists seeds."""
    seeds = shipped.get("seeds")
    if not seeds or SELECTION not in seeds["over_seeds"]:
        return None
    over = seeds["over_seeds"][SELECTION]
    runs = len(seeds["runs"])
    cells = [fmt(over[c], 1 if c == "progress_m" else 3) if c in over else "-" for c in COLUMNS]
    return [f"shipped, mean of {runs} seeds", "(t interval over seeds)", "-", *cells, "-", "-", "-"]


def summary(shipped: dict, runs: dict[str, dict]) -> dict:
    """report.json-like summary: each run's learned headline, style and map figures."""

    def entry(r: dict) -> dict:
        return {
            "headline": {c: r["headline"][SELECTION][c] for c in COLUMNS},
            "default_lambda": r.get("calibration", {}).get(SELECTION, {}).get("default_lambda"),
            "style": r["style"],
            "auroc": {c: m["auroc"] for c, m in r["maps"][SELECTION].items()},
            "checkpoint": r.get("checkpoint", {}),
        }

    return {
        "selection": SELECTION,
        "shipped": entry(shipped),
        "ablations": {n: {"switch": ABLATIONS[n][0], **entry(r)} for n, r in runs.items()},
    }


def markdown(shipped: dict, runs: dict[str, dict]) -> str:
    header = [
        "run",
        "switch",
        "lambda",
        "PDMS-like score",
        "collision",
        "progress (m)",
        "style ordered share",
        "drivability change",
        "AUROC dynamic",
    ]
    rows = [row("shipped (seed 0)", "-", shipped)]
    if extra := seed_row(shipped):
        rows.append(extra)
    rows += [row(n, f"`{ABLATIONS[n][0]}`", r) for n, r in runs.items()]
    what = [f"- `{n}` (`{ABLATIONS[n][0]}`): {ABLATIONS[n][1]}" for n in runs]
    lines = [
        "# wote ablations (synthetic world)",
        "",
        f"The `{SELECTION}` selection at its validation lambda, on the same {shipped['scenes']} test scenes "
        f"(seed {shipped['seed']}); means with 95% bootstrap intervals over scenes. Every run is the shipped "
        "command (600 steps, batch 8, lr 1e-3, training seed 0, then calibrated) with one switch. Style ordered "
        "share: scenes whose dynamic band cost is conservative > neutral > aggressive; drivability change: the "
        "relative L1 change of the drivability channel across styles; AUROC of the learned dynamic channel "
        "against the run's own binary target (style_free: the neutral-margin mask before smoothing). "
        "These are not NAVSIM numbers.",
        "",
        *_table(header, rows),
        "",
        *what,
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shipped", type=Path, required=True, help="the shipped run's report.json")
    parser.add_argument("--dir", type=Path, required=True, help="directory of <ablation>/report.json")
    parser.add_argument("--out", type=Path, help="README.md to write (default DIR/README.md); ablations.json beside")
    args = parser.parse_args(argv)
    shipped = json.loads(args.shipped.read_text())
    runs = {n: json.loads(p.read_text()) for n in ABLATIONS if (p := args.dir / n / "report.json").is_file()}
    if not runs:
        parser.error(f"no ablation reports under {args.dir} (expected {', '.join(ABLATIONS)}/report.json)")
    out = args.out or args.dir / "README.md"
    out.write_text(markdown(shipped, runs))
    out.with_name("ablations.json").write_text(json.dumps(summary(shipped, runs), indent=2) + "\n")
    print(f"wrote {out} and {out.with_name('ablations.json')} ({len(runs)} ablations)")


if __name__ == "__main__":
    main()
