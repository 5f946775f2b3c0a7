"""model.eval.rule_fit: its per-channel costs add up to the graph's anchor cost, its lambda choice on a hand-made
case, and one small run of the CLI on the world as it is."""

import json

import numpy as np
import pytest
import torch

from model.config import WoteConfig
from model.eval import rule_fit
from model.eval.rule_fit import FitScenes, channel_costs, one_se_choice, score_combination
from model.fusion import anchor_cost
from model.rule import rule_cost_logits
from tests.model.test_rule import UNIT, _scene


def test_channel_costs_add_up_to_the_anchor_cost_of_the_rule_logits():
    semantic = _scene().expand(3, -1, -1)
    g = torch.Generator().manual_seed(0)
    anchors = torch.rand(3, 7, UNIT.horizon, 2, generator=g) * torch.tensor([8.0, 8.0]) - torch.tensor([0.0, 4.0])
    want = anchor_cost(rule_cost_logits(semantic, UNIT), anchors, UNIT)
    torch.testing.assert_close(channel_costs(semantic, anchors, UNIT, chunk=2).sum(dim=1), want)


def test_the_best_lambda_is_the_smallest_that_moves_the_choice_to_the_best_anchor(monkeypatch):
    monkeypatch.setattr(rule_fit, "LAMBDAS", (0.25, 1.0, 4.0))
    # anchor 0: the host's favourite (r = 0 vs -3), costly (c = 5, penalty -softplus(5) = -5.007) and poorly scored
    # by the driving metrics; by hand, lambda 0.25 keeps it (-1.25 > -3), lambda 1 and 4 move to anchor 1
    score = np.array([[0.2, 0.9, 0.5]] * 2)
    data = FitScenes(
        semantic=torch.zeros(2, 1, 1, dtype=torch.uint8),
        anchors=torch.zeros(2, 3, 1, 2),
        scores=torch.tensor([[0.0, -3.0, -5.0]] * 2),
        target=torch.ones(2, dtype=torch.long),
        metrics={m: score for m in rule_fit.METRICS},
    )
    row = score_combination(data, torch.tensor([[5.0, -20.0, -20.0]] * 2), calibrate=False)
    assert row["lambda"] == 1.0 and row["score"] == pytest.approx(0.9)
    assert (row["scale"], row["offset"]) == (1.0, 0.0)


def _row(dyn: float, per_scene: list[float]) -> dict:
    margins = dict.fromkeys(rule_fit.MARGIN_FIELDS, 0.5) | {"rule_margin_dynamic": dyn}
    return margins | {"score": float(np.mean(per_scene)), "per_scene": np.asarray(per_scene)}


def test_the_one_se_rule_takes_the_least_margin_that_the_scenes_cannot_tell_from_the_best():
    best = _row(1.0, [0.9, 0.5, 0.7, 0.3])
    # by hand: differences from the best (-0.1, 0.1, -0.1, 0.0) have mean -0.025 and standard error 0.048
    close = _row(0.25, [0.8, 0.6, 0.6, 0.3])
    # (-0.2, -0.2, -0.2, -0.2): mean -0.2 with standard error 0, so it is told apart although its margin is least
    worse = _row(0.0, [0.7, 0.3, 0.5, 0.1])
    assert one_se_choice([best, close, worse]) is close
    assert one_se_choice([best, worse]) is best


def test_the_cli_scores_every_combination_and_prints_its_choice(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(rule_fit, "MARGINS", (0.0, 1.0))
    monkeypatch.setattr(rule_fit, "SIGMAS", (0.0,))
    monkeypatch.setattr(rule_fit, "LAMBDAS", (1.0, 16.0))
    record = tmp_path / "fit.json"
    rule_fit.main(["--scenes", "3", "--batch-size", "2", "--record", str(record)])
    out, rec = capsys.readouterr().out, json.loads(record.read_text())
    rows = rec["rows"]
    assert len(rows) == 2**3 and [r["score"] for r in rows] == sorted((r["score"] for r in rows), reverse=True)
    assert all(r["lambda"] in (1.0, 16.0) and 0.0 <= r["score"] <= 1.0 for r in rows)
    chosen = rec["chosen"]
    assert any(all(r[k] == v for k, v in chosen.items()) for r in rows)
    assert " ".join(f"{k}={v:g}" for k, v in chosen.items()) in out
    WoteConfig(**chosen)  # the printed values make a valid config


def test_the_cli_explains_itself(capsys):
    with pytest.raises(SystemExit) as exit_:
        rule_fit.main(["--help"])
    assert exit_.value.code == 0 and "--calibrate" in capsys.readouterr().out
