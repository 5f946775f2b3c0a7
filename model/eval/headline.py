"""The wote report's headline: each selection at its default lambda against the native scores, every figure a
mean over test scenes with its 95% bootstrap interval (model.eval.stats), and the goals they are held to.
Every goal stays in the report, met or not."""

from __future__ import annotations

import numpy as np

from model.contract import COST_SOURCES
from model.eval.selection import EXPERT, NATIVE
from model.eval.stats import apart, bootstrap, mean_interval, ratio_interval

HEADLINE_METRICS = (
    "score",
    "collision",
    "offroad",
    "progress_m",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "l2",
)
GOAL_CR_CUT = 0.40  # relative cut of the native collision rate, every cost source (the original goal)
GOAL_RULE_CUT = 0.20  # the rule source's cut ...
GOAL_PROGRESS = 0.90  # ... while keeping this share of the native progress (m); learned and residual too


def collision_cut(source: dict[str, np.ndarray], native: dict[str, np.ndarray]) -> dict[str, float]:
    """1 - collision rate / native collision rate, with the paired interval."""
    r = ratio_interval(source["collision"], native["collision"])
    return {"value": 1.0 - r["value"], "lo": 1.0 - r["hi"], "hi": 1.0 - r["lo"]}


def headline(per_scene: dict[str, dict[str, np.ndarray]]) -> dict[str, dict]:
    """Native, each source at its default lambda and the expert's own plan: means with intervals, progress as a
    share of the expert's, and (all but native) the paired comparisons with native: collision cut, progress
    kept, PDMS-like gain."""
    native, out = per_scene[NATIVE], {}
    for name in (NATIVE, *COST_SOURCES, EXPERT):
        m = per_scene[name]
        row = {k: mean_interval(m[k]) for k in HEADLINE_METRICS}
        row["progress_of_expert"] = ratio_interval(m["progress_m"], m["expert_progress_m"])
        if name != NATIVE:
            row["collision_cut"] = collision_cut(m, native)
            row["progress_kept"] = ratio_interval(m["progress_m"], native["progress_m"])
            row["score_gain"] = bootstrap(lambda a, b: a.mean() - b.mean(), m["score"], native["score"])
        out[name] = row
    return out


def goal(value: dict[str, float], target: str, met: bool) -> dict:
    return {"value": value["value"], "interval": [value["lo"], value["hi"]], "target": target, "met": bool(met)}


def headline_goals(report: dict) -> dict[str, dict]:
    """The planning goals: every source's collision cut, the rule's cut at kept progress, learned and residual
    progress, and learned's PDMS-like score above native's with the intervals apart."""
    h, out = report["headline"], {}
    for source in COST_SOURCES:
        cut = h[source]["collision_cut"]
        out[f"collision_cut_{source}"] = goal(cut, f">= {GOAL_CR_CUT}", cut["value"] >= GOAL_CR_CUT)
    rule = h["rule"]
    out["collision_cut_rule_min"] = goal(
        rule["collision_cut"], f">= {GOAL_RULE_CUT}", rule["collision_cut"]["value"] >= GOAL_RULE_CUT
    )
    for source in COST_SOURCES:
        kept = h[source]["progress_kept"]
        out[f"progress_kept_{source}"] = goal(kept, f">= {GOAL_PROGRESS} of native", kept["value"] >= GOAL_PROGRESS)
    learned, native = h["learned"]["score"], h[NATIVE]["score"]
    out["pdms_learned_over_native"] = goal(
        learned, f"interval above native's [{native['lo']:.3f}, {native['hi']:.3f}]", apart(learned, native)
    )
    return out
