"""`python -m model.eval.convergence`: is a training run's loss flat at its end? One number per run from its
JSON-lines log (model.train): the change of the plan loss across the last 20% of steps, read off a least-squares
line through them, with its 95% interval, as a share of the loss there (flat: the interval holds 0, no fall or rise
shows; its width says how large a change the noise of one batch per step could hide); and the means of the last
two 10% windows. Writes convergence.json and a figure of the curves."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

TAIL = 0.2  # the share of steps at the end that has to be flat
Z_975 = 1.96  # normal quantile: a tail holds hundreds of steps, where Student-t's is the same to 2 decimals
SMOOTH = 100  # steps in the running mean of the figure


def read_log(path: Path, key: str = "plan") -> np.ndarray:
    """One loss per step, in step order."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    return np.array([r[key] for r in sorted(rows, key=lambda r: r["step"])], dtype=np.float64)


def line_fit(y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y against its index and the slope's standard error (residuals taken independent:
    each step draws a new batch)."""
    t = np.arange(len(y), dtype=np.float64)
    tc = t - t.mean()
    slope = float((tc * (y - y.mean())).sum() / (tc * tc).sum())
    resid = y - y.mean() - slope * tc
    se = float(np.sqrt((resid * resid).sum() / (len(y) - 2) / (tc * tc).sum()))
    return slope, se


def window_mean(y: np.ndarray) -> dict[str, float]:
    """Mean with its 95% normal interval."""
    half = Z_975 * y.std(ddof=1) / np.sqrt(len(y))
    return {"value": float(y.mean()), "lo": float(y.mean() - half), "hi": float(y.mean() + half)}


def convergence(losses: np.ndarray, tail: float = TAIL) -> dict:
    """The check of one run: the fitted change across the last `tail` of steps (slope times the steps it spans)
    relative to the mean loss there, with its 95% interval; `flat` when that interval holds 0."""
    n = len(losses)
    y = losses[n - max(int(round(tail * n)), 3) :]
    slope, se = line_fit(y)
    span, level = len(y) - 1, float(y.mean())
    rel = [(slope + z * se) * span / level for z in (0.0, -Z_975, Z_975)]
    half = len(y) // 2
    return {
        "steps": n,
        "tail_steps": len(y),
        "tail_mean": level,
        "change": {"value": rel[0], "lo": rel[1], "hi": rel[2]},  # share of tail_mean
        "windows": [window_mean(y[:half]), window_mean(y[half:])],  # the last two 10% windows (tail = 20%)
        "flat": bool(rel[1] <= 0.0 <= rel[2]),
    }


def running_mean(y: np.ndarray, width: int = SMOOTH) -> np.ndarray:
    """Mean of each full window of `width` steps (len(y) - width + 1 values)."""
    c = np.cumsum(np.concatenate([[0.0], y]))
    return (c[width:] - c[:-width]) / width


def figure_curves(curves: dict[str, np.ndarray], path: Path, tail: float = TAIL) -> None:
    """The plan loss of every run (running mean over SMOOTH steps), one panel per variant (a run named
    "VARIANT sSEED"), the checked tail shaded."""
    import matplotlib.pyplot as plt

    from model.metrics.figures import save_figure

    groups: dict[str, dict[str, np.ndarray]] = {}
    for name, y in curves.items():
        groups.setdefault(name.rsplit(" s", 1)[0], {})[name] = y
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.2), sharey=True, squeeze=False)
    for ax, (group, runs) in zip(axes[0], groups.items(), strict=True):
        for name, y in runs.items():
            ax.plot(np.arange(SMOOTH, len(y) + 1), running_mean(y), lw=0.8, label=name)
        n = max(len(y) for y in runs.values())
        ax.axvspan((1 - tail) * n, n, color="grey", alpha=0.15)
        ax.set_title(f"{group} (last {tail:.0%} shaded: the check)", fontsize=8)
        ax.set_xlabel("step", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
    axes[0, 0].set_ylabel(f"plan loss (m, running mean of {SMOOTH} steps)", fontsize=7)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log", action="append", required=True, metavar="NAME=LOG", help="a run's training log")
    parser.add_argument("--out", type=Path, required=True, help="directory for convergence.json and curves.png")
    parser.add_argument("--key", default="plan", help="the logged loss to check")
    args = parser.parse_args(argv)
    curves = {name: read_log(Path(path), args.key) for name, path in (s.split("=", 1) for s in args.log)}
    checks = {name: convergence(y) for name, y in curves.items()}
    args.out.mkdir(parents=True, exist_ok=True)
    flat = "the 95% interval of the change across the tail holds 0"
    record = {"loss": args.key, "tail": TAIL, "flat": flat, "runs": checks}
    (args.out / "convergence.json").write_text(json.dumps(record, indent=2) + "\n")
    figure_curves(curves, args.out / "curves.png")
    for name, c in checks.items():
        ch = c["change"]
        print(f"{name}: {c['tail_mean']:.3f}, change {ch['value']:+.1%} [{ch['lo']:+.1%}, {ch['hi']:+.1%}]", end="")
        print(" flat" if c["flat"] else " NOT flat")
    print(f"wrote {args.out / 'convergence.json'} and {args.out / 'curves.png'}")


if __name__ == "__main__":
    main()
