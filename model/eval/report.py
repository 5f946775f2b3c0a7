"""The report of one evaluation: report.json, report.md (the same numbers as tables) and the figures."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from model.eval.loop import evaluate, style_maps
from model.metrics.driving import COLUMNS
from model.metrics.figures import figure_styles, most_crowded
from model.metrics.stats import fmt
from model.presets import PlanS, preset_for

SCENES_DIR = "scenes"  # the per-scene CSVs, beside report.json


def _fmt(v: float) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def _table(header: list[str], rows: list[list]) -> list[str]:
    """A markdown table, its cells formatted by _fmt."""
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    return lines + ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows]


def markdown(report: dict) -> str:
    """report.md: the same numbers as report.json, as tables."""
    h, w = report["grid"]
    lines = [
        f"# {report['preset']} on the synthetic world",
        "",
        f"Held-out synthetic scenes: {report['scenes']} (seed {report['seed']}), grid {h}x{w}. "
        "These are not nuScenes or NAVSIM numbers.",
        "",
    ]
    if ckpt := report.get("checkpoint"):
        lines += [f"Checkpoint `{ckpt['file']}`, sha256 `{ckpt['sha256']}`.", ""]
    lines += ["## Cost map against ground truth", ""]
    maps = [[source, c, m["auroc"], m["iou"]] for source, chans in report["maps"].items() for c, m in chans.items()]
    lines += _table(["source", "channel", "AUROC", "IoU@0.5"], maps)
    lines += ["", "## Planning", ""]
    rows = report["planning"]
    cols = list(next(iter(rows.values())).keys())
    lines += _table(["selection", *cols], [[name, *(v[c] for c in cols)] for name, v in rows.items()])
    if "collision_cut" in report:
        cuts = ", ".join(f"{k} {_fmt(v)}" for k, v in report["collision_cut"].items())
        lines += ["", "Collision-rate cut against native: " + cuts]
    lines += headline_lines(report) + seed_lines(report)
    lines += ["", "## Style", ""] + _table(["metric", "value"], [[k, v] for k, v in report["style"].items()])
    lines += ["", "## Goals", ""]
    goals = [
        [k, g["value"], _interval(g), g["target"], "yes" if g["met"] else "no"] for k, g in report["goals"].items()
    ]
    return "\n".join(lines + _table(["goal", "value", "95% interval", "target", "met"], goals)) + "\n"


def _interval(g: dict) -> str:
    return f"[{g['interval'][0]:.3f}, {g['interval'][1]:.3f}]" if "interval" in g else "-"


def headline_lines(report: dict) -> list[str]:
    """The headline table: each selection (wote: at its default lambda), means with 95% bootstrap intervals over
    scenes."""
    if "headline" not in report:
        return []
    rows = report["headline"]
    cols = list(dict.fromkeys(c for row in rows.values() for c in row))  # native has no comparison columns
    lam = {k: v["default_lambda"] for k, v in report.get("calibration", {}).items()}
    names = [f"{n} (lambda {lam[n]:g})" if n in lam else n for n in rows]
    title = "default lambda, mean" if lam else "mean"
    lines = ["", f"### Headline: {title} [95% bootstrap interval over scenes]", ""]
    body = [[name, *(fmt(v[c]) if c in v else "-" for c in cols)] for name, v in zip(names, rows.values(), strict=True)]
    lines += _table(["selection", *cols], body)
    if lam:
        cal = [[k, v["scale"], v["offset"], v["default_lambda"]] for k, v in report["calibration"].items()]
        note = "Calibration (c -> scale c + offset, fitted on training scenes; lambda chosen on validation scenes):"
        lines += ["", note, ""] + _table(["source", "scale", "offset", "default lambda"], cal)
    return lines


def seed_lines(report: dict) -> list[str]:
    """Training seeds of the same configuration: each run's headline figure, and their mean [95% t interval]."""
    if "seeds" not in report:
        return []
    seeds = report["seeds"]
    runs = list(seeds["runs"])
    lines = ["", f"### Training seeds (shipped weights: {seeds['shipped']})", ""]
    body = [
        [f"{sel}: {m}", *(seeds["runs"][r]["headline"][sel][m]["value"] for r in runs), fmt(v)]
        for sel, metrics in seeds["over_seeds"].items()
        for m, v in metrics.items()
    ]
    return lines + _table(["selection: metric", *runs, "mean [95% t interval over seeds]"], body)


def write_scene_csvs(out: Path, names: tuple[str, ...], per_scene: dict, tokens: list[str]) -> list[Path]:
    """One NAVSIM per-scene CSV per selection (token, valid, the sub-metrics, score; an `average` row last)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in names:
        m = per_scene[name]
        path = out / f"{name}.csv"
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["token", "valid", *COLUMNS])
            w.writerows([[t, True, *(f"{m[c][i]:.6g}" for c in COLUMNS)] for i, t in enumerate(tokens)])
            w.writerow(["average", True, *(f"{np.mean(m[c]):.6g}" for c in COLUMNS)])
        paths.append(path)
    return paths


def figure_of_styles(model: PlanS, kept: dict, path: Path) -> None:
    """The four channels of the most crowded kept scene under the three styles, beside its ground truth."""
    b, samples = kept["batch"], kept["samples"]
    i = most_crowded(kept)
    one = {k: v[i : i + 1] for k, v in b.items()}
    rows = {"ground truth": b["cost_gt"][i].numpy()}
    maps = style_maps(preset_for(model.cfg), model, one, samples[i : i + 1])
    rows |= {name: m[0].numpy() for name, m in maps.items()}
    title = (
        f"{model.cfg.name}: learned cost map under three styles "
        f"(synthetic scene, ego speed {samples[i].scene.speed:.1f} m/s)"
    )
    figure_styles(rows, model.cfg, title, path)


def write_report(
    model: PlanS,
    out: Path,
    scenes: int,
    seed: int,
    batch_size: int,
    variants: dict[str, PlanS] | None = None,
    checkpoint: Path | None = None,
    regime: str = "stress",
) -> tuple[dict, list[Path]]:
    """Evaluate and write report.json, report.md, the figures and (wote) the per-scene CSVs into `out`;
    returns the report and the files written (besides the preset's planning figure)."""
    out.mkdir(parents=True, exist_ok=True)
    report, kept, per_scene, tokens = evaluate(model, scenes, seed, batch_size, variants, regime)
    if checkpoint is not None:
        report["checkpoint"] = {"file": checkpoint.name, "sha256": hashlib.sha256(checkpoint.read_bytes()).hexdigest()}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(markdown(report))
    preset = preset_for(model.cfg)
    csvs = write_scene_csvs(out / SCENES_DIR, preset.scene_csvs, per_scene, tokens) if preset.scene_csvs else []
    with torch.no_grad():
        figure_of_styles(model, kept, out / "styles.png")
        preset.figure(model, variants or {}, kept, out)
    return report, [out / "report.json", out / "report.md", out / "styles.png", *csvs]
