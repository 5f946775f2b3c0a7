"""`python -m model.eval.pooled`: resworld's coupling variants over training seeds, on the same test scenes.
Every checkpoint (variant x seed) is run on each scene of one pass, so the comparisons are paired per scene; a
figure pooled over seeds is the mean over scenes of each scene's mean over seeds, its 95% interval the bootstrap
over scenes (model.metrics.stats). Overall and on the scenes where the host is obstacle-blind. Also each run's
convergence (model.eval.convergence, from the log beside its checkpoint) and its cost gates g_h. Writes
pooled.json, pooled.md, the per-scene CSVs and the loss curves."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.checkpoint import load_checkpoint
from model.eval.convergence import convergence, figure_curves, read_log
from model.eval.seeds import t_interval
from model.metrics.driving import previous_pose
from model.metrics.measures import NEITHER, horizon_metrics
from model.metrics.stats import bootstrap, mean_interval, ratio_interval
from model.presets import PlanS, preset_for
from model.presets.resworld import HOST_PLAN, MAIN, couple, host_plan_metrics
from model.world import EVAL_SPLIT
from model.world.expert import REGIMES, ego_history
from model.world.scene import SPEED_RANGE, sample_scene

Runs = dict[tuple[str, int], PlanS]  # (variant, training seed) -> model
PerScene = dict[str, np.ndarray]  # metric -> (N,)


def blindness_draw(key: tuple[int, ...], index: int, cfg, history_len: int) -> float:
    """The uniform draw that makes the host of scene (*key, index) blind when it is below the regime's share
    (REGIMES): model.world.sample_world's draws replayed up to host_reference's first (the sample keeps no flag)."""
    rng = np.random.default_rng([*key, index])
    style = rng.uniform(0.0, 1.0, 2)
    _, ego = ego_history(rng, style, rng.uniform(*SPEED_RANGE), history_len, cfg.dt)
    sample_scene(rng, cfg, float(ego[0]), style)  # expert_trajectory draws nothing
    return float(rng.random())


def evaluate_runs(
    runs: Runs, scenes: int, seed: int, batch_size: int, regime: str
) -> tuple[dict, PerScene, np.ndarray]:
    """Per run and for the host's plan the per-scene horizon metrics, and each scene's blind flag, over the test
    scenes of plans-eval (the same keys: a run's figures match its plans-eval report)."""
    first = next(iter(runs.values()))
    cfg, preset = first.cfg, preset_for(first.cfg)
    world, acc, host, blind = preset.world(regime), {run: [] for run in runs}, [], []
    with torch.no_grad():
        for chunk in tqdm(range(0, scenes, batch_size), desc="pooled resworld", unit="batch"):
            key, size = (EVAL_SPLIT, seed, chunk), min(batch_size, scenes - chunk)
            batch, samples = world.batch(key, size)
            previous = np.stack([previous_pose(s.history) for s in samples])
            for run, model in runs.items():
                wp = couple(model, batch).waypoints.double().numpy()
                acc[run].append(horizon_metrics(samples, wp, previous, cfg.dt))
            host.append(host_plan_metrics(samples, previous, cfg.dt))
            draws = [blindness_draw(key, i, cfg, preset.history_len) for i in range(size)]
            blind.append(np.array(draws) < REGIMES[regime])
    return {run: concat(parts) for run, parts in acc.items()}, concat(host), np.concatenate(blind)


def concat(parts: list[PerScene]) -> PerScene:
    return {k: np.concatenate([p[k] for p in parts]).astype(np.float64) for k in parts[0]}


def seed_mean(per_run: dict, variant: str) -> PerScene:
    """Each scene's mean over the training seeds of one variant (those it was run for)."""
    runs = [m for (v, _), m in per_run.items() if v == variant]
    return {k: np.mean([m[k] for m in runs], axis=0) for k in runs[0]}


def pooled_table(per_run: dict, host: PerScene, mask: np.ndarray, main: str = MAIN, base: str = NEITHER) -> dict:
    """selection -> metric -> {value, lo, hi} on the scenes of `mask`: every variant pooled over seeds, the host's
    plan, `main - base`, the mean of the per-scene differences of the seed means (paired per scene), and the ratio
    `main / base` of the pooled means (paired too)."""
    means = {v: seed_mean(per_run, v) for v in dict.fromkeys(v for v, _ in per_run)}
    out = {v: {k: mean_interval(x[mask]) for k, x in m.items()} for v, m in means.items()}
    out[HOST_PLAN] = {k: mean_interval(x[mask]) for k, x in host.items()}
    if main in means and base in means:
        a, b = means[main], means[base]
        out[f"{main} - {base}"] = {k: bootstrap(np.mean, (a[k] - b[k])[mask]) for k in a}
        out[f"{main} / {base}"] = {k: ratio_interval(a[k][mask], b[k][mask]) for k in a}  # the paper's -42%: 0.58
    return out


def seed_differences(per_run: dict, mask: np.ndarray, metric: str, main: str = MAIN, base: str = NEITHER) -> dict:
    """`main - base` of one metric for each training seed (paired bootstrap over the scenes of `mask`), and the
    mean over seeds with its Student-t interval: the spread that training seeds add."""
    seeds = sorted({s for v, s in per_run if v == main and (base, s) in per_run})
    each = {s: bootstrap(np.mean, (per_run[main, s][metric] - per_run[base, s][metric])[mask]) for s in seeds}
    return {"per_seed": each, "over_seeds": t_interval([d["value"] for d in each.values()])}


def gate_values(model: PlanS) -> np.ndarray:
    """(layers, heads) g_h = sigmoid(gate_logit) of every refinement layer; (0, 0) without gates."""
    layers = model.graphs["coupler"].planner.layers
    gates = [torch.sigmoid(layer.attn.gate.gate_logit).detach().numpy() for layer in layers if model.cfg.use_gate]
    return np.stack(gates).astype(np.float64) if gates else np.zeros((0, 0))


GATE_MOVED = 0.1  # a run's gates moved when some abs(g_h - 0.5) >= 0.1 (the last round's weights: within 0.04)
L2_3S_MAX = 2.0  # m: `neither` good enough to build on (issue 21)
DIFF_3S_MAX = -0.05  # `both - neither` collision within 3 s, pooled, its paired interval below 0 too (issue 21)


def targets(table: dict, checks: dict, gates: dict, main: str = MAIN, base: str = NEITHER) -> dict:
    """The round's resworld targets on the pooled table of every scene, each with its figure and whether met."""
    base_runs = [c for name, c in checks.items() if name.startswith(f"{base} s")]
    l2 = table[base]["l2_3s"] if base in table else None
    moved = {name: round(float(np.abs(np.asarray(g["values"]) - 0.5).max()), 3) for name, g in gates.items() if g}
    diff = table.get(f"{main} - {base}", {}).get("collision_3s")
    return {
        f"{base}_converged_l2_3s": {
            "value": l2,
            "flat_runs": f"{sum(c['flat'] for c in base_runs)} of {len(base_runs)}",
            "target": f"every run flat and pooled L2 at 3 s <= {L2_3S_MAX} m",
            "met": bool(l2 and base_runs and all(c["flat"] for c in base_runs) and l2["value"] <= L2_3S_MAX),
        },
        "gates_moved": {
            "value": moved,
            "target": f"in every run some abs(g_h - 0.5) >= {GATE_MOVED}",
            "met": bool(moved) and min(moved.values()) >= GATE_MOVED,
        },
        f"{main}_minus_{base}_collision_3s": {
            "value": diff,
            "target": f"<= {DIFF_3S_MAX}, pooled paired interval below 0",
            "met": bool(diff) and diff["value"] <= DIFF_3S_MAX and diff["hi"] < 0,
        },
    }


def write_scene_csvs(out: Path, per_run: dict, host: PerScene, blind: np.ndarray, seed: int) -> None:
    """scenes/host_plan.csv and scenes/seed{S}/{variant}.csv: token, host_blind and the horizon metrics."""
    from model.eval.loop import scene_token

    def write(path: Path, m: PerScene) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["token", "host_blind", *m])
            w.writerows([scene_token(seed, i), int(b), *(f"{m[k][i]:.6g}" for k in m)] for i, b in enumerate(blind))

    write(out / "scenes" / "host_plan.csv", host)
    for (variant, s), m in per_run.items():
        write(out / "scenes" / f"seed{s}" / f"{variant.replace(' ', '_')}.csv", m)


def gate_summary(model: PlanS) -> dict:
    """min, median, max and every g_h (layer by layer) of a model with gates; {} without."""
    g = gate_values(model)
    if not g.size:
        return {}
    return {"min": float(g.min()), "median": float(np.median(g)), "max": float(g.max()), "values": g.tolist()}


def cell(x: dict) -> str:
    return f"{x['value']:.3f} [{x['lo']:.3f}, {x['hi']:.3f}]"


def markdown(r: dict) -> str:
    """pooled.md: the pooled tables, the per-seed differences, convergence, gates and targets."""
    lines = [
        "# resworld coupling variants, pooled over training seeds",
        "",
        f"{r['scenes']} test scenes (seed {r['seed']}, regime {r['regime']}, grid {r['grid'][0]}x{r['grid'][1]}), "
        f"the host blind in {r['blind_scenes']}; training seeds {r['train_seeds']}. Mean over scenes of each scene's "
        "mean over seeds [95% bootstrap interval over scenes]. Synthetic world, not nuScenes.",
    ]
    for subset, table in r["pooled"].items():
        metrics = list(next(iter(table.values())))
        lines += ["", f"## {subset} scenes", "", "| selection | " + " | ".join(metrics) + " |"]
        lines += ["|---" * (len(metrics) + 1) + "|"]
        lines += [f"| {sel} | " + " | ".join(cell(row[m]) for m in metrics) + " |" for sel, row in table.items()]
    lines += ["", "## both - neither per training seed (paired over scenes) and over seeds (t interval)", ""]
    lines += ["| scenes: metric | " + " | ".join(f"seed {s}" for s in r["train_seeds"]) + " | over seeds |"]
    lines += ["|---" * (len(r["train_seeds"]) + 2) + "|"]
    for subset, by_metric in r["seeds"].items():
        for metric, d in by_metric.items():
            each = " | ".join(cell(d["per_seed"][s]) for s in d["per_seed"])
            lines += [f"| {subset}: {metric} | {each} | {cell(d['over_seeds'])} |"]
    lines += ["", "## Convergence: plan loss over the last 20% of steps", ""]
    lines += ["| run | steps | mean | change across it [95%] | last two 10% windows | flat |", "|---" * 6 + "|"]
    for name, c in r["convergence"].items():
        ch, (w1, w2) = c["change"], c["windows"]
        change = f"{ch['value']:+.1%} [{ch['lo']:+.1%}, {ch['hi']:+.1%}]"
        lines += [f"| {name} | {c['steps']} | {c['tail_mean']:.3f} | {change} | {cell(w1)}, {cell(w2)} | {c['flat']} |"]
    lines += [
        "",
        "## Cost gates g_h (every head of every layer)",
        "",
        "| run | min | median | max |",
        "|---|---|---|---|",
    ]
    lines += [f"| {n} | {g['min']:.3f} | {g['median']:.3f} | {g['max']:.3f} |" for n, g in r["gates"].items()]
    lines += ["", "## Targets", "", "| target | value | met |", "|---|---|---|"]
    for name, t in r["targets"].items():
        v = t["value"]
        shown = cell(v) if isinstance(v, dict) and "lo" in v else json.dumps(v)
        lines += [f"| {name}: {t['target']} | {shown} | {'yes' if t['met'] else 'no'} |"]
    return "\n".join(lines) + "\n"


def load_runs(patterns: dict[str, str], seeds: list[int], grid: dict) -> tuple[Runs, dict[tuple[str, int], Path]]:
    """Every variant's checkpoint for every training seed: its path pattern with {seed} filled in; a missing one
    is skipped and named (the report lists the runs it holds), a variant with none stops the run."""
    paths = {(v, s): Path(p.format(seed=s)) for v, p in patterns.items() for s in seeds}
    for run, p in list(paths.items()):
        if not p.is_file():
            print(f"model.eval.pooled: no checkpoint {p}: {run[0]} seed {run[1]} left out")
            del paths[run]
    if absent := set(patterns) - {v for v, _ in paths}:
        raise SystemExit(f"model.eval.pooled: no checkpoint of {', '.join(sorted(absent))} for any seed")
    return {run: load_checkpoint(p, **grid).eval() for run, p in paths.items()}, paths


def run_logs(paths: dict[tuple[str, int], Path]) -> dict[str, np.ndarray]:
    """The plan loss of each run whose training log lies beside its checkpoint (model.train's default log)."""
    logs = {f"{v} s{s}": p.parent / "resworld_train_log.jsonl" for (v, s), p in paths.items()}
    return {name: read_log(log) for name, log in logs.items() if log.is_file()}


def report(args: argparse.Namespace, runs: Runs, paths: dict, curves: dict) -> dict:
    """Evaluate every run and assemble pooled.json (CSVs and the curves written beside it)."""
    per_run, host, blind = evaluate_runs(runs, args.scenes, args.seed, args.batch_size, args.regime)
    write_scene_csvs(args.out, per_run, host, blind, args.seed)
    subsets = {"all": np.ones_like(blind), "blind-host": blind, "seeing-host": ~blind}
    pooled = {name: pooled_table(per_run, host, mask) for name, mask in subsets.items()}
    metrics = ("collision_1s", "collision_2s", "collision_3s", "l2_3s")
    seeds = {name: {m: seed_differences(per_run, mask, m) for m in metrics} for name, mask in subsets.items()}
    checks = {name: convergence(y) for name, y in curves.items()}
    gates = {f"{v} s{s}": gate_summary(m) for (v, s), m in runs.items() if m.cfg.use_gate}
    cfg = next(iter(runs.values())).cfg
    return {
        "scenes": args.scenes,
        "seed": args.seed,
        "batch_size": args.batch_size,
        "regime": args.regime,
        "grid": [cfg.grid_h, cfg.grid_w],
        "train_seeds": args.train_seeds,
        "checkpoints": {f"{v} s{s}": str(p) for (v, s), p in paths.items()},
        "blind_scenes": int(blind.sum()),
        "pooled": pooled,
        "seeds": seeds,
        "per_run": {f"{v} s{s}": {k: mean_interval(x) for k, x in m.items()} for (v, s), m in per_run.items()},
        "convergence": checks,
        "gates": gates,
        "targets": targets(pooled["all"], checks, gates),
    }


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--variant",
        action="append",
        required=True,
        metavar="NAME=PATTERN",
        help="a variant's checkpoint, {seed} standing for the training seed",
    )
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2], help="the training seeds")
    parser.add_argument("--out", type=Path, required=True, help="directory for pooled.json, .md, scenes/, curves")
    parser.add_argument("--scenes", type=int, default=500, help="held-out test scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the test scenes (as plans-eval)")
    parser.add_argument("--batch-size", type=int, default=4, help="scenes per batch (part of each scene's seed)")
    parser.add_argument("--regime", choices=tuple(REGIMES), default="stress", help="the world's regime")
    parser.add_argument("--grid", type=int, nargs=2, metavar=("H", "W"), help="evaluate at another grid")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    grid = {"grid_h": args.grid[0], "grid_w": args.grid[1]} if args.grid else {}
    patterns = dict(item.split("=", 1) for item in args.variant)
    runs, paths = load_runs(patterns, args.train_seeds, grid)
    curves = run_logs(paths)
    args.out.mkdir(parents=True, exist_ok=True)
    r = report(args, runs, paths, curves)
    (args.out / "pooled.json").write_text(json.dumps(r, indent=2) + "\n")
    (args.out / "pooled.md").write_text(markdown(r))
    if curves:
        figure_curves(curves, args.out / "curves.png")
    print(markdown(r))
    print(f"wrote {args.out / 'pooled.json'}, pooled.md, scenes/ and curves.png")


if __name__ == "__main__":
    main()
