"""plans-eval's per-scene CSVs in NAVSIM's format, read back by plans-analyze; the band-switch selector by hand;
the bootstrap intervals against the normal approximation."""

import csv
import json

import numpy as np
import pytest
import torch

from model.analyze import analyze, read_scores
from model.analyze import main as analyze_main
from model.checkpoint import save_checkpoint
from model.eval.seeds import seed_summary
from model.evaluate import main
from model.metrics.driving import COLUMNS
from model.metrics.selection import with_derived
from model.metrics.stats import bootstrap, mean_interval, ratio_interval
from model.presets import PlanS
from tests.model.world_fixtures import tiny_wote

SOURCES = ("native", "rule", "learned", "residual")


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    torch.manual_seed(0)
    ckpt = save_checkpoint(PlanS(tiny_wote()), tmp / "m.safetensors")
    main(["--checkpoint", str(ckpt), "--out", str(tmp / "rep"), "--scenes", "6", "--batch-size", "3"])
    args = ["--checkpoint", str(ckpt), "--out", str(tmp / "navsim"), "--scenes", "6", "--batch-size", "3"]
    main([*args, "--regime", "navsim"])
    return tmp / "rep"


def test_every_source_gets_a_navsim_csv_whose_score_recomputes_from_its_columns(evaluated):
    report = json.loads((evaluated / "report.json").read_text())
    for name in SOURCES:
        with (evaluated / "scenes" / f"{name}.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert list(rows[0]) == ["token", "valid", *COLUMNS]
        scenes = [r for r in rows if r["token"] != "average"]
        assert len(scenes) == 6 and len({r["token"] for r in scenes}) == 6
        v = {c: np.array([float(r[c]) for r in scenes]) for c in COLUMNS}
        weighted = (5 * v["ego_progress"] + 5 * v["time_to_collision_within_bound"] + 2 * v["comfort"]) / 12
        np.testing.assert_allclose(
            v["score"], v["no_at_fault_collisions"] * v["drivable_area_compliance"] * weighted, atol=1e-5
        )
        assert v["score"].mean() == pytest.approx(report["planning"][name]["score"], abs=1e-5)


def test_plans_analyze_reads_the_csvs_and_joins_every_scene(evaluated, tmp_path):
    paths = [str(evaluated / "scenes" / f"{n}.csv") for n in SOURCES]
    analyze_main([*paths, "--out", str(tmp_path)])
    res = json.loads((tmp_path / "analysis.json").read_text())
    assert res["scenes"] == 6 and res["baseline"] == "native"
    native = read_scores(paths[0])
    assert res["mean_score"]["native"] == pytest.approx(np.mean([r["score"] for r in native.values()]))


def test_goals_keep_every_source_and_intervals_hold_their_value(evaluated):
    stress = json.loads((evaluated / "report.json").read_text())
    navsim = json.loads((evaluated.parent / "navsim" / "report.json").read_text())
    assert (stress["regime"], navsim["regime"]) == ("stress", "navsim")
    for source in ("learned", "rule", "residual"):
        assert {f"collision_cut_{source}", f"safe_ep_{source}", f"lambda_interior_{source}"} <= set(stress["goals"])
        assert {f"pdms_gain_{source}", f"ttc_up_{source}", f"ep_kept_{source}"} <= set(navsim["goals"])
        # an uncalibrated model serves lambda 1: inside the sweep
        assert stress["goals"][f"lambda_interior_{source}"] == {
            "value": 1.0,
            "target": "inside (0.25, 64)",
            "met": True,
        }
    assert {"collision_cut_rule_interval", "rule_vs_learned"} <= set(stress["goals"]) ^ set(navsim["goals"])
    for report in (stress, navsim):
        for row in report["headline"].values():
            for x in row.values():
                assert x["lo"] - 1e-9 <= x["value"] <= x["hi"] + 1e-9 or np.isnan(x["value"])
        assert set(report["calibration"]) == {"learned", "rule", "residual"}


def test_safe_ep_is_progress_only_where_the_plan_neither_collides_nor_leaves_the_road():
    out = {
        "ego_progress": np.array([0.8, 0.9, 0.7, 1.0]),
        "no_at_fault_collisions": np.array([1.0, 0.5, 1.0, 0.0]),
        "drivable_area_compliance": np.array([1.0, 1.0, 0.0, 1.0]),
    }

    class Sample:
        expert = np.zeros((8, 2))

    derived = with_derived(out, np.zeros((4, 8, 2)), [Sample()] * 4)
    np.testing.assert_allclose(derived["safe_ep"], [0.8, 0.0, 0.0, 0.0])


def test_band_switch_picks_the_best_variant_per_baseline_band_by_hand():
    scores = {
        "wote": [0.95, 0.85, 0.0, 0.0, 0.7],
        "rule": [0.9, 0.85, 0.5, 0.2, 0.8],
        "learned": [0.95, 0.8, 0.9, 0.2, 0.6],
    }
    sub = {c: 1.0 for c in COLUMNS[:-1]}
    tables = {n: {t: {**sub, "score": s} for t, s in zip("abcde", v, strict=True)} for n, v in scores.items()}
    res = analyze(tables)["band_switch"]
    # hard {c, d}: learned 0.55 > rule 0.35; medium {b, e}: rule 0.825 > learned 0.70; easy {a}: learned 0.95
    assert res["choice"] == {"hard (<0.7)": "learned", "medium (0.7-0.9)": "rule", "easy (>=0.9)": "learned"}
    assert res["mean_score"] == pytest.approx((0.95 + 0.85 + 0.9 + 0.2 + 0.8) / 5)


def test_bootstrap_interval_matches_the_normal_approximation_of_a_mean():
    x = np.random.default_rng(1).random(400) < 0.3
    ci = mean_interval(x)
    half = 1.96 * x.std() / np.sqrt(len(x))
    assert ci["value"] == pytest.approx(x.mean())
    assert ci["lo"] == pytest.approx(x.mean() - half, abs=0.01) and ci["hi"] == pytest.approx(x.mean() + half, abs=0.01)


def test_paired_bootstrap_of_identical_columns_has_no_width():
    x = np.random.default_rng(2).random(50)
    r = ratio_interval(x, x)
    assert r["value"] == r["lo"] == r["hi"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unequal"):
        bootstrap(np.mean, x, x[:10])


def test_seed_summary_is_the_mean_with_a_student_t_interval_by_hand():
    def report(score):
        row = {m: {"value": score, "lo": score, "hi": score} for m in ("score", "collision", "progress_m")}
        return {"headline": {"native": row}}

    res = seed_summary({"seed 0": report(0.2), "seed 1": report(0.4)}, "seed 0")
    s = res["over_seeds"]["native"]["score"]
    half = 12.706 * np.std([0.2, 0.4], ddof=1) / np.sqrt(2)  # t(0.975, 1 dof)
    assert s["value"] == pytest.approx(0.3) and s["lo"] == pytest.approx(0.3 - half) and s["runs"] == 2
    assert res["shipped"] == "seed 0" and set(res["runs"]) == {"seed 0", "seed 1"}


def test_seed_summary_lists_only_the_selections_every_run_has():
    row = {"l2_3s": {"value": 1.0, "lo": 1.0, "hi": 1.0}}
    shipped = {"headline": {"both": row, "neither": row, "style aux": row}}  # a variant only the shipped run has
    res = seed_summary({"seed 0": shipped, "seed 1": {"headline": {"neither": row, "both": row}}}, "seed 0", ("l2_3s",))
    assert list(res["over_seeds"]) == ["both", "neither"]
