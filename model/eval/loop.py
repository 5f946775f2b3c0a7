"""The evaluation loop: held-out synthetic scenes in batches, each batch measured by its preset's hooks and
by the shared map and style metrics, then averaged into the report dict."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from model.calibration import get_calibration
from model.metrics.measures import (
    STYLES,
    goals,
    map_metrics,
    style_band,
    style_metrics,
    style_summary,
)
from model.presets import PlanS, Preset, preset_for
from model.world import EVAL_SPLIT, WorldSample


class Evaluation(NamedTuple):
    report: dict  # what report.json holds
    kept: dict  # one batch and its samples, for the figures
    per_scene: dict  # selection -> metric -> (N,) array over the test scenes
    tokens: list[str]  # one name per test scene, in order


def scene_token(seed: int, index: int) -> str:
    """A test scene's name in the per-scene CSVs: its split, evaluation seed and index."""
    return f"test-{seed}-{index:05d}"


def style_maps(preset: Preset, model: PlanS, batch: dict[str, torch.Tensor], samples: list[WorldSample]) -> dict:
    """The learned cost map (B, 4, H, W) under each named style."""
    codes = {name: preset.eval_style(model, samples, style) for name, style in STYLES.items()}
    return {name: preset.cost_map(model, batch, code) for name, code in codes.items()}


def _append(acc: dict, new: dict) -> None:
    """acc[k] (list) += new[k] for nested dicts of arrays."""
    for k, v in new.items():
        if isinstance(v, dict):
            _append(acc.setdefault(k, {}), v)
        else:
            acc.setdefault(k, []).append(v)


def _concat(acc: dict) -> dict:
    """Nested lists of per-batch arrays -> nested per-scene arrays."""
    return {k: _concat(v) if isinstance(v, dict) else np.concatenate(v) for k, v in acc.items()}


def _mean(per_scene: dict) -> dict:
    """Nested per-scene arrays -> nested means (nan-aware), as plain floats."""
    return {k: _mean(v) if isinstance(v, dict) else float(np.nanmean(v)) for k, v in per_scene.items()}


def evaluate(
    model: PlanS,
    scenes: int,
    seed: int,
    batch_size: int,
    variants: dict[str, PlanS] | None = None,
    regime: str = "stress",
) -> Evaluation:
    """Run the held-out (test) scenes, split EVAL_SPLIT: distinct from training and validation scenes, in one of
    the world's regimes (model.world.expert.REGIMES)."""
    cfg, preset = model.cfg, preset_for(model.cfg)
    world, variants = preset.world(regime), variants or {}
    probs, gts, plan, style = {}, [], {}, {}
    keep = None
    with torch.no_grad():
        for chunk in tqdm(range(0, scenes, batch_size), desc=f"plans-eval {cfg.name}", unit="batch"):
            b, samples = world.batch((EVAL_SPLIT, seed, chunk), min(batch_size, scenes - chunk))
            maps, metrics = preset.evaluate_batch(model, variants, b, samples)
            for source, m in maps.items():
                probs.setdefault(source, []).append(m)
            gts.append(b.get("cost_mask", b["cost_gt"]).numpy())  # style_free: its binary masks, not the smoothed
            _append(plan, metrics)
            band = torch.from_numpy(style_band(samples, cfg))
            _append(style, style_metrics(style_maps(preset, model, b, samples), band))
            keep = keep or (b, samples)
    per_scene = _concat(plan)
    report = {
        "preset": cfg.name,
        "world": "synthetic (model.world)",
        "scenes": scenes,
        "seed": seed,
        "split": EVAL_SPLIT,
        "regime": regime,
        "grid": [cfg.grid_h, cfg.grid_w],
    }
    if calibration := get_calibration(model):
        report["calibration"] = {k: dataclasses.asdict(v) for k, v in calibration.items()}
    report["maps"] = {source: map_metrics(p, gts) for source, p in probs.items()}
    report["planning"] = _mean(per_scene)
    report["style"] = style_summary(style)
    report |= preset.summarize(report, per_scene)
    report["goals"] = goals(report, preset.goals(report))
    tokens = [scene_token(seed, i) for i in range(scenes)]
    return Evaluation(report, {"batch": keep[0], "samples": keep[1]}, per_scene, tokens)
