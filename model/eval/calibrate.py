"""`python -m model.eval.calibrate`: fit each wote cost source's calibration and default lambda, and write a
checkpoint that carries them (same weights). Every number here is measured in the synthetic world.

- scale and offset on the anchor cost c, per source, on TRAINING scenes: they maximise the log-likelihood of the
  expert's nearest anchor under the fused scores at lambda = 1, the planning loss the learned and residual maps
  are trained with. It needs no driving metric and no held-out scene, and it makes an inert cost (the rule's c sits
  where log(1 - sigmoid(c)) is about 0) bite exactly as much as imitating the expert asks for.
- the default lambda, per source, on VALIDATION scenes (a split of their own, apart from plans-eval's test scenes)
  of both regimes of the world (model.world.expert.REGIMES: the same scenes, hosts blind in 60% and 12% of them):
  the lambda of the sweep with the best PDMS-like score (model.metrics.driving) averaged over the two regimes, one
  lambda served whatever the host. A lambda at either end of the sweep is recorded as such (`at_edge`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.calibration import (
    Calibration,
    SourceCalibration,
    identity,
    set_calibration,
    to_json,
)
from model.checkpoint import load_checkpoint, save_checkpoint
from model.contract import COST_SOURCES
from model.fusion import fuse_rewards
from model.losses import nearest_anchor
from model.metrics.selection import LAMBDAS, candidate_tables, choose, selection_metrics
from model.presets import PlanS, preset_for
from model.presets.wote import scorer_outputs
from model.world import TRAIN_SPLIT
from model.world.expert import REGIMES

VALID_SPLIT = 2  # first entry of a validation scene's seed: training scenes use 0, plans-eval's test scenes 1
TRAIN_SCENES, VALID_SCENES = 256, 300


def collect(
    model: PlanS, split: int, seed: int, scenes: int, batch_size: int, tables: bool, regime: str = "stress"
) -> dict:
    """Over `scenes` scenes of a split: each source's uncalibrated anchor cost (N, A), the native scores (N, A),
    the expert's nearest anchor (N,) and, if asked, every candidate's driving metrics and per-scene samples."""
    world = preset_for(model.cfg).world(regime)
    acc = {"costs": {s: [] for s in COST_SOURCES}, "scores": [], "target": []}
    acc |= {"tables": [], "samples": [], "anchors": []}
    with torch.no_grad():
        for chunk in tqdm(range(0, scenes, batch_size), desc=f"scenes of split {split}", leave=False):
            batch, samples = world.batch((split, seed, chunk), min(batch_size, scenes - chunk))
            for source, out in scorer_outputs(model, batch).items():
                acc["costs"][source].append(out.anchor_cost)
            acc["scores"].append(batch["scores"])
            acc["target"].append(nearest_anchor(batch["anchors"], batch["expert"]))
            if tables:
                acc["tables"] += candidate_tables(samples, batch["anchors"], model.cfg.dt)[0]
                acc["samples"] += samples
                acc["anchors"].append(batch["anchors"])
    out = {
        "costs": {s: torch.cat(v) for s, v in acc["costs"].items()},
        "scores": torch.cat(acc["scores"]),
        "target": torch.cat(acc["target"]),
    }
    return out | (
        {"tables": acc["tables"], "samples": acc["samples"], "anchors": torch.cat(acc["anchors"])} if tables else {}
    )


def collect_regimes(model: PlanS, split: int, seed: int, scenes: int, batch_size: int) -> dict[str, dict]:
    """`collect` with driving tables in every regime. The regimes share every scene, anchor and expert and differ
    only in the host's plan (model.world), so the tables, samples and anchors of the first serve all of them and
    the others collect only their costs and native scores."""
    first, *others = REGIMES
    base = collect(model, split, seed, scenes, batch_size, True, first)
    shared = {k: base[k] for k in ("tables", "samples", "anchors")}
    return {first: base} | {r: collect(model, split, seed, scenes, batch_size, False, r) | shared for r in others}


def fit_scale_offset(cost: torch.Tensor, scores: torch.Tensor, target: torch.Tensor) -> tuple[float, float]:
    """(scale, offset) maximising sum log softmax(r + log(1 - sigmoid(scale c + offset)))[target] (lambda = 1);
    the scale is fitted as its log, so it stays positive."""
    params = torch.zeros(2, dtype=torch.float64, requires_grad=True)  # log scale, offset
    c, r = cost.double(), scores.double()
    opt = torch.optim.LBFGS([params], max_iter=200, tolerance_grad=1e-9, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(fuse_rewards(r, params[0].exp() * c + params[1], 1.0), target)
        loss.backward()
        return loss

    opt.step(closure)
    return float(params[0].detach().exp()), float(params[1].detach())


def lambda_sweep(cost: torch.Tensor, valid: dict) -> dict[float, dict[str, float]]:
    """Mean PDMS-like score, collision rate and progress (m) at every lambda of the sweep, on validation scenes."""
    out = {}
    for lam in LAMBDAS:
        m = selection_metrics(valid["tables"], choose(valid["scores"], cost, lam), valid["samples"], valid["anchors"])
        out[lam] = {k: float(np.mean(m[k])) for k in ("score", "collision", "progress_m")}
    return out


def calibrate(
    model: PlanS, seed: int, train_scenes: int, valid_scenes: int, batch_size: int
) -> tuple[Calibration, dict]:
    """Fit every source's calibration (training scenes) and default lambda (validation scenes of both regimes);
    returns it and the record of the fit (every source's validation sweep in each regime)."""
    set_calibration(model, identity(model))
    train = collect(model, TRAIN_SPLIT, seed, train_scenes, batch_size, tables=False)
    valid = collect_regimes(model, VALID_SPLIT, seed, valid_scenes, batch_size)
    calibration, record = (
        {},
        {
            "train_scenes": train_scenes,
            "valid_scenes": valid_scenes,
            "seed": seed,
            "train_split": TRAIN_SPLIT,
            "valid_split": VALID_SPLIT,
            "regimes": list(REGIMES),
            "lambdas": list(LAMBDAS),
            "sources": {},
        },
    )
    for source in COST_SOURCES:
        scale, offset = fit_scale_offset(train["costs"][source], train["scores"], train["target"])
        tables = {r: lambda_sweep(scale * v["costs"][source] + offset, v) for r, v in valid.items()}
        pooled = {lam: float(np.mean([t[lam]["score"] for t in tables.values()])) for lam in LAMBDAS}
        best = max(LAMBDAS, key=lambda lam: (pooled[lam], -lam))  # a tie goes to the smaller lambda
        calibration[source] = SourceCalibration(scale, offset, best)
        record["sources"][source] = {
            "scale": scale,
            "offset": offset,
            "default_lambda": best,
            "at_edge": best in (LAMBDAS[0], LAMBDAS[-1]),
            "validation_mean_score": {f"{lam:g}": v for lam, v in pooled.items()},
            "validation": {r: {f"{lam:g}": v for lam, v in t.items()} for r, t in tables.items()},
        }
    record["native_validation"] = {}
    for r, v in valid.items():
        native = selection_metrics(v["tables"], v["scores"].argmax(dim=1).numpy(), v["samples"], v["anchors"])
        record["native_validation"][r] = {k: float(np.mean(native[k])) for k in ("score", "collision", "progress_m")}
    set_calibration(model, calibration)
    edges = [s for s, v in record["sources"].items() if v["at_edge"]]
    if edges:
        print(f"calibrate: WARNING: the default lambda of {', '.join(edges)} sits at an end of the sweep {LAMBDAS}")
    return calibration, record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a wote checkpoint")
    parser.add_argument("--out", type=Path, required=True, help="the calibrated checkpoint (may be --checkpoint)")
    parser.add_argument("--record", type=Path, help="also write the fit and the validation sweep as JSON here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-scenes", type=int, default=TRAIN_SCENES)
    parser.add_argument("--valid-scenes", type=int, default=VALID_SCENES)
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args(argv)
    model = load_checkpoint(args.checkpoint)
    calibration, record = calibrate(model, args.seed, args.train_scenes, args.valid_scenes, args.batch_size)
    path = save_checkpoint(model, args.out)
    written = [str(path), str(path.with_suffix(".json"))]
    if args.record:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        args.record.write_text(json.dumps(record, indent=2) + "\n")
        written.append(str(args.record))
    print(f"calibration {to_json(calibration)}\nwrote {', '.join(written)}")


if __name__ == "__main__":
    main()
