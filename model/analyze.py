"""`plans-analyze`: the paper's scene-level NAVSIM analysis of per-scene PDM score CSVs.

The first CSV is the baseline. Variants are joined on `token` (valid rows only, the `average` row dropped).
Reports: mean score per variant; difficulty bands by the baseline's score (< 0.7, 0.7-0.9, >= 0.9);
n_chal = the number of the baseline's sub-metrics NC, DAC, EP, TTC, comfort below 0.95 and, per n_chal, the
pairwise win rates with ties excluded; the per-scene oracle (best score per scene over the variants after
the baseline, or over all variants when there is only one after it); and the band-switch selector, which runs in
each difficulty band the pool variant with the best mean there (the paper's "learned on hard scenes, rule
otherwise"; chosen on the same scenes, so a diagnostic like the oracle). Accepts NAVSIM v1 and v2 CSVs."""

from __future__ import annotations

import argparse
import csv
import itertools
import json
from pathlib import Path

import numpy as np

from model.cli import HelpFormatter

BANDS = (("hard (<0.7)", 0.0, 0.7), ("medium (0.7-0.9)", 0.7, 0.9), ("easy (>=0.9)", 0.9, np.inf))
CHALLENGE_THRESHOLD = 0.95
# the paper's S = {NC, DAC, EP, TTC, Cmf}; each entry lists the column names v1 and v2 use for it
CHALLENGE_METRICS = (
    ("no_at_fault_collisions",),
    ("drivable_area_compliance",),
    ("ego_progress",),
    ("time_to_collision_within_bound",),
    ("comfort", "history_comfort"),
)
TRUE = {"true", "1", "1.0", "yes"}


def read_scores(path: str | Path) -> dict[str, dict[str, float]]:
    """token -> {column: value} for the valid scene rows of one CSV (the `average` row and text columns dropped)."""
    rows: dict[str, dict[str, float]] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "token" not in reader.fieldnames or "score" not in reader.fieldnames:
            raise ValueError(f"{path}: needs the columns 'token' and 'score', has {reader.fieldnames}")
        for row in reader:
            token = row["token"]
            if token == "average" or ("valid" in row and str(row["valid"]).strip().lower() not in TRUE):
                continue
            values = {}
            for k, v in row.items():
                try:
                    values[k] = float(v)
                except (TypeError, ValueError):
                    continue
            rows[token] = values
    return rows


def challenge_columns(columns: set[str]) -> list[str]:
    """The CSV's column for each of the paper's challenge sub-metrics."""
    found = []
    for aliases in CHALLENGE_METRICS:
        name = next((a for a in aliases if a in columns), None)
        if name is None:
            raise ValueError(f"no column for sub-metric {aliases[0]!r} (looked for {list(aliases)})")
        found.append(name)
    return found


def analyze(tables: dict[str, dict[str, dict[str, float]]]) -> dict:
    """The analysis of variants (first = baseline), joined on the tokens all of them share."""
    names = list(tables)
    base = tables[names[0]]
    tokens = sorted(set.intersection(*(set(t) for t in tables.values())))
    if not tokens:
        raise ValueError("the CSVs share no valid scene token")
    score = {n: np.array([tables[n][t]["score"] for t in tokens]) for n in names}
    cols = challenge_columns(set(base[tokens[0]]))
    n_chal = np.array([sum(base[t][c] < CHALLENGE_THRESHOLD for c in cols) for t in tokens])
    out: dict = {
        "variants": names,
        "baseline": names[0],
        "scenes": len(tokens),
        "dropped": {n: len(tables[n]) - len(tokens) for n in names},
    }
    out["mean_score"] = {n: float(score[n].mean()) for n in names}
    out["bands"] = []
    for label, lo, hi in BANDS:
        mask = (score[names[0]] >= lo) & (score[names[0]] < hi)
        out["bands"].append(
            {
                "band": label,
                "n": int(mask.sum()),
                **{n: float(score[n][mask].mean()) if mask.any() else None for n in names},
            }
        )
    out["n_chal"] = []
    for k in range(len(cols) + 1):
        mask = n_chal == k
        row = {"n_chal": k, "n": int(mask.sum())}
        for a, b in itertools.combinations(names, 2):
            wins, losses = int((score[b][mask] > score[a][mask]).sum()), int((score[b][mask] < score[a][mask]).sum())
            row[f"{b} over {a}"] = wins / (wins + losses) if wins + losses else None
        out["n_chal"].append(row)
    pool = names[1:] if len(names) > 2 else names
    out["oracle"] = {"over": pool, "mean_score": float(np.max([score[n] for n in pool], axis=0).mean())}
    out["band_switch"] = band_switch(score, names[0], pool)
    return out


def band_switch(score: dict[str, np.ndarray], baseline: str, pool: list[str]) -> dict:
    """Per baseline difficulty band, the pool variant with the best mean score there; the mean of that switch."""
    switched, choice = np.zeros_like(score[baseline]), {}
    for label, lo, hi in BANDS:
        mask = (score[baseline] >= lo) & (score[baseline] < hi)
        if mask.any():
            choice[label] = max(pool, key=lambda n: score[n][mask].mean())
            switched[mask] = score[choice[label]][mask]
    return {"choice": choice, "mean_score": float(switched.mean())}


def _f(v) -> str:
    return "-" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)


def markdown(res: dict) -> str:
    """The analysis as markdown tables."""
    names = res["variants"]
    lines = [
        f"Scenes joined on token: {res['scenes']} (baseline: {res['baseline']})",
        "",
        "| variant | mean score |",
        "|---|---|",
    ]
    lines += [f"| {n} | {_f(v)} |" for n, v in res["mean_score"].items()]
    lines += [f"| oracle over {', '.join(res['oracle']['over'])} | {_f(res['oracle']['mean_score'])} |"]
    switch = ", ".join(f"{band}: {n}" for band, n in res["band_switch"]["choice"].items())
    lines += [f"| band switch ({switch}) | {_f(res['band_switch']['mean_score'])} |", ""]
    lines += ["| difficulty band | N | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    lines += [f"| {b['band']} | {b['n']} | " + " | ".join(_f(b[n]) for n in names) + " |" for b in res["bands"]]
    pairs = [k for k in res["n_chal"][0] if k not in ("n_chal", "n")]
    lines += [
        "",
        "| n_chal | N | " + " | ".join(f"win rate {p}" for p in pairs) + " |",
        "|---|---|" + "---|" * len(pairs),
    ]
    lines += [f"| {r['n_chal']} | {r['n']} | " + " | ".join(_f(r[p]) for p in pairs) + " |" for r in res["n_chal"]]
    return "\n".join(lines) + "\n"


def figure(res: dict, path: Path) -> None:
    """Band means per variant (left) and win rates over n_chal (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = res["variants"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    width = 0.8 / len(names)
    for i, n in enumerate(names):
        vals = [b[n] if b[n] is not None else 0.0 for b in res["bands"]]
        ax1.bar(np.arange(len(res["bands"])) + i * width, vals, width, label=n)
    ax1.set_xticks(
        np.arange(len(res["bands"])) + 0.4 - width / 2, [f"{b['band']}\nN={b['n']}" for b in res["bands"]], fontsize=7
    )
    ax1.set_ylabel("mean PDM score")
    ax1.legend(fontsize=7)
    for p in [k for k in res["n_chal"][0] if k not in ("n_chal", "n")]:
        pts = [(r["n_chal"], r[p]) for r in res["n_chal"] if r[p] is not None]
        if pts:
            ax2.plot(*zip(*pts, strict=True), "o-", label=p)
    ax2.axhline(0.5, color="grey", lw=0.5)
    ax2.set_xlabel("n_chal (baseline sub-metrics < 0.95)")
    ax2.set_ylabel("win rate, ties excluded")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="plans-analyze", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument(
        "csv", nargs="+", help="per-scene score CSVs, baseline first; NAME=PATH names a variant (default: file stem)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="directory for analysis.json, analysis.md and analysis.png (default: print the tables only)",
    )
    args = parser.parse_args(argv)
    tables = {}
    try:
        for item in args.csv:
            name, path = item.split("=", 1) if "=" in item and not Path(item).exists() else (Path(item).stem, item)
            if name in tables:
                raise SystemExit(f"plans-analyze: two variants named {name!r}; name them NAME=PATH")
            tables[name] = read_scores(path)
        res = analyze(tables)
    except (OSError, ValueError) as exc:  # a missing file or a CSV without the columns: one line, no traceback
        raise SystemExit(f"plans-analyze: {exc}") from None
    print(markdown(res))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "analysis.json").write_text(json.dumps(res, indent=2) + "\n")
        (args.out / "analysis.md").write_text(markdown(res))
        figure(res, args.out / "analysis.png")
        print(f"wrote {args.out / 'analysis.json'}, analysis.md and analysis.png")


if __name__ == "__main__":
    main()
