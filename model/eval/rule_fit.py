"""`python -m model.eval.rule_fit`: choose the rule cost's margins and smoothing (model.rule) on TRAINING scenes of
the synthetic world, with whatever world and anchor vocabulary are there now.

The ego's footprint is the world's and is not fitted. For every combination of the grid (the lateral margins of
the dynamic, offroad and static channels, and sigma), the rule's raw anchor cost c of each scene is fused with the
host's native scores, r + lambda * max(-softplus(c), log 1e-6), at each lambda of the sweep; the argmax anchor is
scored with the driving metrics (model.metrics.driving), and a combination scores the mean PDMS-like score at its best
lambda. model.eval.calibrate fits the deployed scale and offset of c later; the sweep reaches far enough to stand
in for the offset (see LAMBDAS), and --calibrate fits both for each combination instead (about 3 s each).

The combination with the best mean score is chosen. Many differ from it by less than a few hundred scenes can tell
apart, so the table marks those within one standard error (of the per-scene difference) of the best, and also
gives the one-standard-error rule's pick, the least total margin among them: a more conservative choice to weigh
with more scenes. Write the chosen values into model.config's defaults by hand (the CLI prints them)."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.config import CHANNEL_WEIGHTS, WoteConfig, sample_map
from model.eval.calibrate import fit_scale_offset
from model.losses import nearest_anchor
from model.metrics.selection import candidate_tables, choose
from model.presets import preset_for
from model.rule import rule_cost_logits
from model.world import TRAIN_SPLIT

MARGINS = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0)  # m of lateral clearance, per channel
SIGMAS = (0.0, 0.5, 1.0, 2.0)  # cost-grid cells
# raw c is about -18 in a free corridor cell, and where -softplus(c) ~ -exp(c), lambda * softplus(c) is about
# softplus(c + log lambda): the sweep stands in for the calibration's offset (about 6, lambda ~ 400, on the
# world's training scenes), so it reaches far beyond the served lambdas to bracket the best one
LAMBDAS = tuple(4.0**k for k in range(-1, 10))  # 0.25 ... 262144
SCENES, SEED = 200, 0
METRICS = ("score", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress")
MARGIN_FIELDS = ("rule_margin_dynamic", "rule_margin_offroad", "rule_margin_static")  # channel order 0..2


@dataclasses.dataclass
class FitScenes:
    """The training scenes the fit scores on: the rule's inputs, the host's scores, the expert's nearest anchor
    and every candidate's driving metrics (metric -> (N, A))."""

    semantic: torch.Tensor  # (N, Hs, Ws) uint8
    anchors: torch.Tensor  # (N, A, T, 2)
    scores: torch.Tensor  # (N, A)
    target: torch.Tensor  # (N,)
    metrics: dict[str, np.ndarray]


def collect(cfg: WoteConfig, scenes: int, seed: int, regime: str, batch_size: int) -> FitScenes:
    """`scenes` training scenes (split TRAIN_SPLIT) of the world as it is, keyed like model.eval.calibrate's."""
    world, acc = preset_for(cfg).world(regime), {"semantic": [], "anchors": [], "scores": [], "target": []}
    tables = []
    for chunk in tqdm(range(0, scenes, batch_size), desc="training scenes", leave=False):
        batch, samples = world.batch((TRAIN_SPLIT, seed, chunk), min(batch_size, scenes - chunk))
        for name in ("semantic", "anchors", "scores"):
            acc[name].append(batch[name])
        acc["target"].append(nearest_anchor(batch["anchors"], batch["expert"]))
        tables += candidate_tables(samples, batch["anchors"], cfg.dt)[0]
    metrics = {m: np.stack([t[m] for t in tables]) for m in METRICS}
    return FitScenes(**{k: torch.cat(v) for k, v in acc.items()}, metrics=metrics)


def channel_costs(semantic: torch.Tensor, anchors: torch.Tensor, cfg: WoteConfig, chunk: int = 32) -> torch.Tensor:
    """Each channel's share of the rule's anchor cost, w_k (1/T) sum_t M_hat_k(anchor_a,t): (N, 4, A); summed
    over channels it is model.fusion.anchor_cost of the rule's logits."""
    w = torch.tensor(CHANNEL_WEIGHTS).view(1, -1, 1)
    out = []
    with torch.no_grad():
        for i in range(0, len(semantic), chunk):
            logits = rule_cost_logits(semantic[i : i + chunk], cfg)  # (b, 4, H, W)
            out.append(w * sample_map(logits, anchors[i : i + chunk], cfg).mean(dim=-1))  # (b, 4, A)
    return torch.cat(out)


def per_margin_costs(data: FitScenes, cfg: WoteConfig) -> dict[tuple[float, float], torch.Tensor]:
    """channel_costs with every channel's margin m and smoothing sigma, by (m, sigma): a channel's cost depends
    only on its own margin, so any combination of margins is a sum of channels of these."""
    out = {}
    for m, sigma in tqdm(list(itertools.product(MARGINS, SIGMAS)), desc="rule maps", leave=False):
        variant = dataclasses.replace(cfg, rule_sigma=sigma, **{f: m for f in MARGIN_FIELDS})
        out[(m, sigma)] = channel_costs(data.semantic, data.anchors, variant)
    return out


def selection(data: FitScenes, cost: torch.Tensor, lam: float) -> dict[str, np.ndarray]:
    """Each driving metric per scene (N,) of the anchor the fused scores pick at `lam`."""
    idx = choose(data.scores, cost, lam)
    return {m: v[np.arange(len(idx)), idx] for m, v in data.metrics.items()}


def score_combination(data: FitScenes, cost: torch.Tensor, calibrate: bool) -> dict:
    """The best lambda of LAMBDAS for one combination's anchor cost (N, A), calibrated first if asked (scale and
    offset as model.eval.calibrate fits them), its driving means and its per-scene scores ("per_scene"); a tie
    goes to the smaller lambda."""
    scale, offset = fit_scale_offset(cost, data.scores, data.target) if calibrate else (1.0, 0.0)
    c = scale * cost + offset
    sweep = {lam: selection(data, c, lam) for lam in LAMBDAS}
    best = max(LAMBDAS, key=lambda lam: (sweep[lam]["score"].mean(), -lam))
    means = {m: float(v.mean()) for m, v in sweep[best].items()}
    return {"lambda": best, "scale": scale, "offset": offset} | means | {"per_scene": sweep[best]["score"]}


def fit(data: FitScenes, cfg: WoteConfig, calibrate: bool) -> list[dict]:
    """Every combination of the grid, best mean first: its margins, sigma, best lambda and driving means."""
    costs, rows = per_margin_costs(data, cfg), []
    for *margins, sigma in tqdm(list(itertools.product(MARGINS, MARGINS, MARGINS, SIGMAS)), desc="grid", leave=False):
        parts = [costs[(m, sigma)][:, k] for k, m in enumerate(margins)]
        cost = sum(parts) + costs[(MARGINS[0], sigma)][:, 3]  # drivability has no margin
        values = dict(zip(MARGIN_FIELDS, margins, strict=True)) | {"rule_sigma": sigma}
        rows.append(values | score_combination(data, cost, calibrate))
    return sorted(rows, key=lambda r: -r["score"])  # a stable sort: a tie keeps the grid's (smaller) order


def within_one_se(row: dict, best: dict) -> bool:
    """Whether a row's mean score is within one standard error of the paired per-scene difference of the best's."""
    d = row["per_scene"] - best["per_scene"]
    return row is best or (len(d) > 1 and d.mean() >= -d.std(ddof=1) / np.sqrt(len(d)))


def one_se_choice(rows: list[dict]) -> dict:
    """Of the rows (best first) within one standard error of the best, the one with the least total margin; a tie
    goes to the higher mean."""
    close = [r for r in rows if within_one_se(r, rows[0])]
    return min(close, key=lambda r: (sum(r[f] for f in MARGIN_FIELDS), -r["score"]))


def edges(row: dict) -> list[tuple[str, float, tuple[float, ...]]]:
    """The fitted values of a row that sit at the top of their grid (or lambda at either end of its sweep)."""
    grids = {f: MARGINS for f in MARGIN_FIELDS} | {"rule_sigma": SIGMAS}
    out = [(f, row[f], g) for f, g in grids.items() if row[f] == max(g) and max(g) > 0]
    return out + ([("lambda", row["lambda"], LAMBDAS)] if row["lambda"] in (min(LAMBDAS), max(LAMBDAS)) else [])


def reference_rows(data: FitScenes) -> dict[str, dict[str, float]]:
    """The native choice and the expert's nearest anchor, scored like a combination: what the fit moves between."""
    rows = np.arange(len(data.target))
    picks = {"native (argmax r)": data.scores.argmax(dim=1).numpy(), "expert's nearest anchor": data.target.numpy()}
    return {name: {m: float(v[rows, idx].mean()) for m, v in data.metrics.items()} for name, idx in picks.items()}


def table(rows: list[dict], refs: dict, top: int) -> str:
    """The best `top` combinations (* within one standard error of the best) and the references, as plain text."""
    head = f"  {'dyn m':>6} {'off m':>6} {'sta m':>6} {'sigma':>6} {'lambda':>7} {'score':>7}"
    lines = [head + f" {'NC':>6} {'DAC':>6} {'EP':>6}"]
    for r in rows[:top]:
        margins = " ".join(f"{r[f]:>6g}" for f in MARGIN_FIELDS)
        mark = "*" if within_one_se(r, rows[0]) else " "
        lines.append(f"{mark} {margins} {r['rule_sigma']:>6g} {r['lambda']:>7g} " + _means(r))
    lines += [f"{name:>37} " + _means(r) for name, r in refs.items()]
    return "\n".join(lines)


def _means(r: dict) -> str:
    return " ".join(f"{r[m]:>{7 if m == 'score' else 6}.3f}" for m in METRICS)


def _public(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "per_scene"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=SCENES, help="training scenes to score on")
    parser.add_argument("--seed", type=int, default=SEED, help="second entry of the training scenes' keys")
    parser.add_argument("--regime", default="stress", help="the world's evaluation regime (model.world)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--calibrate", action="store_true", help="fit each combination's scale and offset first")
    parser.add_argument("--top", type=int, default=15, help="rows of the table to print")
    parser.add_argument("--record", type=Path, help="also write every row of the grid as JSON here")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        parser.error("--scenes must be at least 1")
    cfg = WoteConfig()
    data = collect(cfg, args.scenes, args.seed, args.regime, args.batch_size)
    rows, refs = fit(data, cfg, args.calibrate), reference_rows(data)
    pick = rows[0]
    chosen = {f: pick[f] for f in (*MARGIN_FIELDS, "rule_sigma")}
    cost = channel_costs(data.semantic, data.anchors, dataclasses.replace(cfg, **chosen)).sum(dim=1)
    least = one_se_choice(rows)
    refs[f"one-SE rule: {' '.join(f'{least[f]:g}' for f in (*MARGIN_FIELDS, 'rule_sigma'))}"] = least
    refs[f"chosen, {'raw' if args.calibrate else 'calibrated'} c"] = score_combination(data, cost, not args.calibrate)
    print(
        f"{args.scenes} training scenes (split {TRAIN_SPLIT}, seed {args.seed}, regime {args.regime}), "
        f"{len(rows)} combinations, {'calibrated' if args.calibrate else 'raw'} c, lambda in {LAMBDAS}:"
    )
    print(table(rows, refs, args.top))
    print(f"chosen at lambda {pick['lambda']:g}: " + " ".join(f"{k}={v:g}" for k, v in chosen.items()))
    for name, value, grid in edges(pick):
        print(f"WARNING: {name}={value:g} is at the edge of its grid {grid}: the optimum may lie beyond it")
    if args.record:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        record = {"scenes": args.scenes, "seed": args.seed, "regime": args.regime, "lambdas": LAMBDAS}
        record |= {"calibrated": args.calibrate, "chosen": chosen, "rows": [_public(r) for r in rows]}
        record["references"] = {k: _public(r) for k, r in refs.items()}
        args.record.write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.record}")


if __name__ == "__main__":
    main()
