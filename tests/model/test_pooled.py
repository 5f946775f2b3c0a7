"""resworld over training seeds: the convergence check against a hand-fitted line, the pooled and per-seed
paired differences against hand computations, the blind flag against the world's own sampling, the gates, and the
pooled run against plans-eval's per-scene metrics of the same scenes."""

import numpy as np
import pytest
import torch

from model.eval.convergence import convergence, line_fit, running_mean
from model.eval.loop import evaluate
from model.eval.pooled import blindness_draw, evaluate_runs, gate_values, pooled_table, seed_differences, targets
from model.presets import PlanS
from model.world import EVAL_SPLIT, sample_world
from model.world.expert import REGIMES
from tests.model.world_fixtures import tiny_resworld


def test_the_line_fit_and_the_change_it_gives_match_a_hand_fit():
    """y = 1, 3, 2, 5, 4 at t = 0..4: slope 8 / 10 = 0.8; residuals -0.4, 0.8, -1, 1.2, -0.6 (sum of squares 3.6),
    so the slope's standard error is sqrt(3.6 / 3 / 10); across the 4 steps the line rises 3.2 on a mean of 3."""
    y = np.array([1.0, 3.0, 2.0, 5.0, 4.0])
    slope, se = line_fit(y)
    assert (slope, se) == pytest.approx((0.8, np.sqrt(0.12)))
    c = convergence(y, tail=1.0)
    assert c["change"]["value"] == pytest.approx(3.2 / 3.0)
    assert c["change"]["lo"] == pytest.approx((0.8 - 1.96 * np.sqrt(0.12)) * 4 / 3)
    assert c["tail_mean"] == pytest.approx(3.0) and c["tail_steps"] == 5
    assert [w["value"] for w in c["windows"]] == pytest.approx([2.0, 11.0 / 3.0])  # (1 + 3) / 2, (2 + 5 + 4) / 3


def test_a_falling_loss_is_not_flat_and_a_noisy_plateau_is():
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.3, 3000)
    falling = 2.0 - 2e-4 * np.arange(3000) + noise  # still falls by 0.12 over its last 600 steps
    plateau = 1.4 + noise
    assert not convergence(falling)["flat"] and convergence(falling)["change"]["hi"] < 0
    c = convergence(plateau)
    assert c["flat"] and c["tail_steps"] == 600
    assert c["windows"][1]["value"] == pytest.approx(plateau[2700:].mean())


def test_the_running_mean_by_hand():
    assert running_mean(np.array([1.0, 2.0, 3.0, 6.0]), width=2).tolist() == [1.5, 2.5, 4.5]


def runs_of(**columns: list[list[float]]) -> dict:
    """(variant, seed) -> {"collision_3s": per-scene values} from variant=[seed 0 values, seed 1 values]."""
    return {(v, s): {"collision_3s": np.array(x, dtype=float)} for v, xs in columns.items() for s, x in enumerate(xs)}


def test_the_pooled_difference_is_the_mean_of_the_per_scene_seed_means():
    per_run = runs_of(both=[[1, 0, 1, 0], [1, 1, 0, 0]], neither=[[1, 1, 1, 0], [1, 1, 1, 1]])
    host = {"collision_3s": np.array([1.0, 1.0, 0.0, 0.0])}
    # seed means: both 1, .5, .5, 0; neither 1, 1, 1, .5; differences 0, -.5, -.5, -.5
    every = pooled_table(per_run, host, np.ones(4, dtype=bool))
    assert every["both"]["collision_3s"]["value"] == pytest.approx(0.5)
    assert every["both - neither"]["collision_3s"]["value"] == pytest.approx(-0.375)
    assert every["host plan"]["collision_3s"]["value"] == pytest.approx(0.5)
    assert every["both / neither"]["collision_3s"]["value"] == pytest.approx(0.5 / 0.875)
    blind = pooled_table(per_run, host, np.array([True, True, False, False]))
    assert blind["both"]["collision_3s"]["value"] == pytest.approx(0.75)
    assert blind["both - neither"]["collision_3s"]["value"] == pytest.approx(-0.25)
    # resampling the four differences, k of them 0: P(k = 0) = 0.32, P(k >= 3) = 0.051, P(k = 4) = 0.004, so the
    # 2.5% point is the mean at k = 0 (-0.5) and the 97.5% point the mean at k = 3 (-0.125)
    d = every["both - neither"]["collision_3s"]
    assert (d["lo"], d["hi"]) == pytest.approx((-0.5, -0.125))


def test_the_pooled_difference_is_paired_per_scene():
    """Scenes spread 0..20 m, both 0.2 m better than neither in every scene and seed: the paired interval is the
    shift itself, while each variant's own interval is metres wide."""
    spread = np.linspace(0.0, 20.0, 40)
    per_run = {
        (v, s): {"l2_3s": spread + s - (0.2 if v == "both" else 0.0)} for v in ("both", "neither") for s in (0, 1)
    }
    table = pooled_table(per_run, {"l2_3s": spread}, np.ones(40, dtype=bool))
    d = table["both - neither"]["l2_3s"]
    assert (d["value"], d["lo"], d["hi"]) == pytest.approx((-0.2, -0.2, -0.2))
    assert table["neither"]["l2_3s"]["hi"] - table["neither"]["l2_3s"]["lo"] > 2.0


def test_the_per_seed_differences_and_their_t_interval_by_hand():
    per_run = runs_of(both=[[1, 0, 1, 0], [1, 1, 0, 0]], neither=[[1, 1, 1, 0], [1, 1, 1, 1]])
    d = seed_differences(per_run, np.ones(4, dtype=bool), "collision_3s")
    assert [d["per_seed"][s]["value"] for s in (0, 1)] == pytest.approx([-0.25, -0.5])
    half = 12.706 * np.std([-0.25, -0.5], ddof=1) / np.sqrt(2)  # Student-t, 1 degree of freedom
    assert (d["over_seeds"]["value"], d["over_seeds"]["hi"]) == pytest.approx((-0.375, -0.375 + half))


def test_the_blind_flag_is_the_one_the_world_draws(monkeypatch):
    """A scene's host plan under the stress regime is the always-blind one exactly where the replayed draw is
    below the stress share (sample_world itself, with the share forced to 1 and to 0, gives both plans)."""
    cfg = tiny_resworld()
    monkeypatch.setitem(REGIMES, "always", 1.0)
    monkeypatch.setitem(REGIMES, "never", 0.0)
    flags, told_apart = [], 0
    for i in range(24):
        key = (EVAL_SPLIT, 0, 8)
        plans = {
            r: sample_world(np.random.default_rng([*key, i]), cfg, cfg.history_len, None, r).reference for r in REGIMES
        }
        blind = blindness_draw(key, i, cfg, cfg.history_len) < REGIMES["stress"]
        if not np.allclose(plans["always"], plans["never"]):
            told_apart += 1
            assert np.array_equal(plans["stress"], plans["always" if blind else "never"])
        flags.append(blind)
    assert told_apart >= 8 and 0 < sum(flags) < len(flags)  # 10 of these 24 scenes tell the plans apart


def test_the_gates_are_the_sigmoid_of_their_logits_and_absent_without_gates():
    model = PlanS(tiny_resworld())
    layer = model.graphs["coupler"].planner.layers[0].attn.gate
    with torch.no_grad():
        layer.gate_logit.copy_(torch.tensor([0.0, np.log(3.0), -np.log(3.0), 2.0]))
    g = gate_values(model)
    assert g.shape == (1, 4) and g[0] == pytest.approx([0.5, 0.75, 0.25, 1 / (1 + np.exp(-2.0))], rel=1e-6)
    assert gate_values(PlanS(tiny_resworld(use_gate=False))).size == 0


def test_the_targets_are_met_only_past_their_bounds():
    def table(diff: tuple[float, float, float], l2: float) -> dict:
        lo_hi = dict(zip(("value", "lo", "hi"), diff, strict=True))
        return {"neither": {"l2_3s": {"value": l2, "lo": l2, "hi": l2}}, "both - neither": {"collision_3s": lo_hi}}

    flat, falling = {"neither s0": {"flat": True}}, {"neither s0": {"flat": False}}
    gates = {"both s0": {"values": [[0.5, 0.61]]}}
    met = targets(table((-0.06, -0.1, -0.01), 1.9), flat, gates)
    assert all(t["met"] for t in met.values())
    assert not targets(table((-0.06, -0.1, 0.01), 1.9), flat, gates)["both_minus_neither_collision_3s"]["met"]
    assert not targets(table((-0.04, -0.1, -0.01), 1.9), flat, gates)["both_minus_neither_collision_3s"]["met"]
    assert not targets(table((-0.06, -0.1, -0.01), 2.1), flat, gates)["neither_converged_l2_3s"]["met"]
    assert not targets(table((-0.06, -0.1, -0.01), 1.9), falling, gates)["neither_converged_l2_3s"]["met"]
    assert not targets(table((-0.06, -0.1, -0.01), 1.9), flat, {"both s0": {"values": [[0.5, 0.59]]}})["gates_moved"][
        "met"
    ]


def test_the_pooled_run_measures_the_scenes_plans_eval_measures():
    torch.manual_seed(0)
    both, neither = PlanS(tiny_resworld()).eval(), PlanS(tiny_resworld(use_prior=False, use_gate=False)).eval()
    ours, host, blind = evaluate_runs({("both", 0): both, ("neither", 0): neither}, 5, 3, 2, "stress")
    theirs = evaluate(both, 5, 3, 2, {"neither": neither}).per_scene
    for name in ("both", "neither"):
        for k, v in theirs[name].items():
            np.testing.assert_array_equal(ours[name, 0][k], v.astype(np.float64))
    np.testing.assert_array_equal(host["l2_3s"], theirs["host plan"]["l2_3s"])
    assert (
        blind.shape == (5,) and blind.dtype == bool
    )  # the flag itself: test_the_blind_flag_is_the_one_the_world_draws
