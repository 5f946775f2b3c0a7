"""plans-analyze on hand-built NAVSIM CSVs; every expected number below is worked out by hand."""

import json

import pytest

from model.analyze import analyze, main, read_scores

V1 = (
    "token,valid,no_at_fault_collisions,drivable_area_compliance,driving_direction_compliance,ego_progress,"
    "time_to_collision_within_bound,comfort,score\n"
)
# token: NC, DAC, DDC, EP, TTC, Cmf -> baseline n_chal (sub-metrics of S below 0.95)
BASE_ROWS = {
    "a": (1, 1, 1, 0.96, 1, 1),  # n_chal 0
    "b": (1, 1, 1, 0.80, 1, 1),  # 1 (EP)
    "c": (0, 1, 1, 0.50, 0, 1),  # 3 (NC, EP, TTC)
    "d": (1, 0, 1, 0.90, 1, 1),  # 2 (DAC, EP)
    "e": (1, 1, 0.5, 1.0, 1, 1),  # 0 (DDC is not in S)
}
SCORES = {
    "wote": {"a": 0.95, "b": 0.85, "c": 0.0, "d": 0.0, "e": 0.7},
    "rule": {
        "a": 0.90,
        "b": 0.85,
        "c": 0.5,
        "d": 0.2,
        "e": 0.8,
        "g": 1.0,
    },  # g is not in the others: dropped by the join
    "learned": {"a": 0.95, "b": 0.80, "c": 0.9, "d": 0.2, "e": 0.6},
}


def write_v1(path, scores):
    lines = [V1]
    for tok, s in scores.items():
        sub = BASE_ROWS.get(tok, (1, 1, 1, 1, 1, 1))
        lines.append(f"{tok},True,{','.join(map(str, sub))},{s}\n")
    lines.append("f,False,0,0,0,0,0,0,0.0\n")  # invalid: dropped
    lines.append("average,True,0.8,0.8,0.9,0.8,0.8,1.0,0.5\n")
    path.write_text("".join(lines))
    return path


@pytest.fixture
def csvs(tmp_path):
    return [write_v1(tmp_path / f"{name}.csv", s) for name, s in SCORES.items()]


def test_read_scores_drops_the_average_and_invalid_rows(csvs):
    rows = read_scores(csvs[0])
    assert sorted(rows) == ["a", "b", "c", "d", "e"]
    assert rows["b"]["ego_progress"] == 0.80 and rows["b"]["score"] == 0.85


def test_bands_win_rates_and_oracle_match_the_hand_computation(csvs):
    res = analyze({p.stem: read_scores(p) for p in csvs})
    assert res["scenes"] == 5 and res["dropped"]["rule"] == 1
    assert res["mean_score"] == pytest.approx({"wote": 0.5, "rule": 0.65, "learned": 0.69})
    hard, medium, easy = res["bands"]
    assert (hard["n"], medium["n"], easy["n"]) == (2, 2, 1)
    assert hard["rule"] == pytest.approx(0.35) and hard["learned"] == pytest.approx(0.55) and hard["wote"] == 0.0
    assert (
        medium["wote"] == pytest.approx(0.775)
        and medium["rule"] == pytest.approx(0.825)
        and medium["learned"] == pytest.approx(0.7)
    )
    assert easy["learned"] == pytest.approx(0.95)
    chal = {r["n_chal"]: r for r in res["n_chal"]}
    assert [chal[k]["n"] for k in range(6)] == [2, 1, 1, 1, 0, 0]
    assert chal[0]["learned over rule"] == 0.5  # a won, e lost
    assert chal[1]["learned over rule"] == 0.0
    assert chal[2]["learned over rule"] is None  # d is a tie: no decided case
    assert chal[3]["learned over rule"] == 1.0
    assert chal[0]["rule over wote"] == 0.5
    assert res["oracle"]["over"] == ["rule", "learned"]
    assert res["oracle"]["mean_score"] == pytest.approx(0.74)


def test_v2_columns_are_accepted_and_history_comfort_counts_as_comfort(tmp_path):
    header = (
        "token,valid,log_name,no_at_fault_collisions,drivable_area_compliance,driving_direction_compliance,"
        "traffic_light_compliance,ego_progress,time_to_collision_within_bound,lane_keeping,history_comfort,"
        "extended_comfort,score\n"
    )
    base = tmp_path / "base.csv"
    base.write_text(
        header
        + "x,True,log1,1,1,1,1,1,1,1,0.5,1,0.9\n"
        + "y,True,log1,1,1,1,1,1,1,1,1,1,1.0\n"
        + "average,True,,1,1,1,1,1,1,1,0.75,1,0.95\n"
    )
    other = tmp_path / "other.csv"
    other.write_text(header + "x,True,log1,1,1,1,1,1,1,1,1,1,1.0\ny,True,log1,1,1,1,1,1,1,1,1,1,0.8\n")
    res = analyze({"base": read_scores(base), "other": read_scores(other)})
    chal = {r["n_chal"]: r["n"] for r in res["n_chal"]}
    assert chal[1] == 1 and chal[0] == 1  # x has history_comfort 0.5
    assert res["oracle"]["over"] == ["base", "other"] and res["oracle"]["mean_score"] == pytest.approx(1.0)


def test_cli_writes_table_json_and_png(csvs, tmp_path, capsys):
    out = tmp_path / "out"
    main([str(p) for p in csvs] + ["--out", str(out)])
    assert "hard (<0.7)" in capsys.readouterr().out
    assert json.loads((out / "analysis.json").read_text())["scenes"] == 5
    assert (out / "analysis.png").stat().st_size > 1000


def test_missing_columns_are_reported(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("token,valid\nx,True\n")
    with pytest.raises(ValueError, match="score"):
        read_scores(bad)
