"""The wote report's headline: each selection at its default lambda against the native scores, every figure a
mean over test scenes with its 95% bootstrap interval (model.metrics.stats), and the goals they are held to.
Every goal stays in the report, met or not."""

from __future__ import annotations

import numpy as np

from model.contract import COST_SOURCES
from model.metrics.selection import EXPERT, LAMBDAS, NATIVE
from model.metrics.stats import bootstrap, mean_interval, ratio_interval

HEADLINE_METRICS = (
    "score",
    "collision",
    "offroad",
    "progress_m",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "safe_ep",
    "l2",
)
# stress regime (the host blind in 60% of scenes)
GOAL_CR_CUT = 0.60  # relative cut of the native collision rate, every cost source
GOAL_RULE_CUT_LO = 0.40  # ... and the rule's interval above this
GOAL_SAFE_EP = 0.90  # every source's safe EP as a share of the expert's
# navsim regime (blind in about 12%): the paper's "other sub-metrics nearly unchanged" and its ranking
GOAL_UNCHANGED = 0.05  # EP and comfort within this relative distance of native's
GOAL_RULE_GAP = 0.01  # the rule's PDMS-like within this of learned's, or above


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
            row["safe_ep_of_expert"] = ratio_interval(m["safe_ep"], per_scene[EXPERT]["safe_ep"])
            row["ep_kept"] = ratio_interval(m["ego_progress"], native["ego_progress"])
            row["comfort_kept"] = ratio_interval(m["comfort"], native["comfort"])
            row["ttc_gain"] = bootstrap(
                lambda a, b: a.mean() - b.mean(),
                m["time_to_collision_within_bound"],
                native["time_to_collision_within_bound"],
            )
            row["progress_kept"] = ratio_interval(m["progress_m"], native["progress_m"])
            row["score_gain"] = bootstrap(lambda a, b: a.mean() - b.mean(), m["score"], native["score"])
        out[name] = row
    out["rule"]["score_vs_learned"] = bootstrap(
        lambda a, b: a.mean() - b.mean(), per_scene["rule"]["score"], per_scene["learned"]["score"]
    )
    return out


def goal(value: dict[str, float], target: str, met: bool) -> dict:
    return {"value": value["value"], "interval": [value["lo"], value["hi"]], "target": target, "met": bool(met)}


def headline_goals(report: dict) -> dict[str, dict]:
    """The planning goals of the report's regime (every one reported, met or not), and for every source its
    default lambda strictly inside the sweep (a choice at an end means the optimum was never bracketed)."""
    h, out = report["headline"], {}
    if report.get("regime", "stress") == "stress":
        out |= stress_goals(h)
    else:
        out |= navsim_goals(h)
    for source, cal in report.get("calibration", {}).items():
        lam = cal["default_lambda"]
        interior = LAMBDAS[0] < lam < LAMBDAS[-1]
        target = f"inside ({LAMBDAS[0]:g}, {LAMBDAS[-1]:g})"
        out[f"lambda_interior_{source}"] = {"value": lam, "target": target, "met": interior}
    return out


def stress_goals(h: dict) -> dict[str, dict]:
    """Every source cuts native collisions by GOAL_CR_CUT (the rule's interval above GOAL_RULE_CUT_LO too) and
    keeps GOAL_SAFE_EP of the expert's safe EP."""
    out = {}
    for source in COST_SOURCES:
        cut = h[source]["collision_cut"]
        out[f"collision_cut_{source}"] = goal(cut, f">= {GOAL_CR_CUT}", cut["value"] >= GOAL_CR_CUT)
        kept = h[source]["safe_ep_of_expert"]
        out[f"safe_ep_{source}"] = goal(kept, f">= {GOAL_SAFE_EP} of the expert's", kept["value"] >= GOAL_SAFE_EP)
    rule = h["rule"]["collision_cut"]
    out["collision_cut_rule_interval"] = goal(rule, f"interval above {GOAL_RULE_CUT_LO}", rule["lo"] > GOAL_RULE_CUT_LO)
    return out


def navsim_goals(h: dict) -> dict[str, dict]:
    """Every source's PDMS-like above native's (paired interval above 0), TTC up with EP and comfort within
    GOAL_UNCHANGED of native's, and the rule within GOAL_RULE_GAP of learned or above."""
    out = {}
    for source in COST_SOURCES:
        gain = h[source]["score_gain"]
        out[f"pdms_gain_{source}"] = goal(gain, "paired interval above 0", gain["lo"] > 0.0)
        ttc = h[source]["ttc_gain"]
        out[f"ttc_up_{source}"] = goal(ttc, "> 0", ttc["value"] > 0.0)
        for name in ("ep_kept", "comfort_kept"):
            kept = h[source][name]
            out[f"{name}_{source}"] = goal(
                kept, f"within {GOAL_UNCHANGED:.0%} of native", abs(kept["value"] - 1.0) <= GOAL_UNCHANGED
            )
    gap = h["rule"]["score_vs_learned"]
    out["rule_vs_learned"] = goal(gap, f">= -{GOAL_RULE_GAP}", gap["value"] >= -GOAL_RULE_GAP)
    return out
