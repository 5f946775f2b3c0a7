"""The paper's setting as ablation switches (issue 16 item 4): the style-free target against a hand-built smoothed
mask, the lagged and noisy host, the decoder without AdaFiLM or style, training without the cost loss, and every
switch through config_from_dict and plans-train --set."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from export.onnx_export import export_graph, preset_metadata
from export.verify import parity
from model.checkpoint import load_checkpoint
from model.config import WoteConfig, config_from_dict
from model.decoder import CostMapDecoder
from model.eval.ablations import main as ablation_main
from model.eval.loop import evaluate
from model.metrics.measures import map_metrics
from model.presets import PlanS, preset_for
from model.train import TrainConfig, main, train
from model.world import EVAL_SPLIT
from model.world.raster import PEDESTRIAN_ID, VEHICLE_ID, cost_gt, cost_masks, future_occupancy, semantic_raster
from model.world.scene import STATIC, VEHICLE, Scene
from service.engine import Engine
from tests.model.world_fixtures import TINY_WOTE, tiny_wote

WEIGHTS = Path(__file__).resolve().parents[2] / "weights"

SWITCHES = {  # each switch's non-default value
    "cost_target": "styled",
    "host_future": "noisy",
    "use_film": False,
    "use_style": False,
    "cost_loss_weight": 0.0,
    "target_sigma_m": 2.0,
}
# 1 m cells over 16 x 16 m, so a 1.5 m sigma spans several cells on both axes
SMALL_FRAME = dict(grid_h=16, grid_w=16, x_min=0.0, x_max=16.0, y_min=-8.0, y_max=8.0, target_sigma_m=1.5)
EGO_SPEED, LANE = 8.0, 3.5


def straight_scene(style=(0.2, 0.9), agents: bool = True) -> Scene:
    """A straight two-lane road (ego lane and one to the left); a cone at (10, 3.5) and a car at (6, 3.5) doing
    2 m/s along x."""
    boxes = [[10.0, 3.5, 0.0, 0.25, 0.25, 0.0, STATIC]] + ([[6.0, 3.5, 0.0, 2.3, 0.95, 2.0, VEHICLE]] if agents else [])
    return Scene(0.0, LANE, np.array([0.0, LANE]), 2.0, np.array(boxes), EGO_SPEED, np.array(style))


def hand_masks(cfg) -> np.ndarray:
    """straight_scene's four masks by hand: axis-aligned boxes, the neutral margin (0.8 + 0.15 v) x 1.0."""
    xs = cfg.x_min + (np.arange(cfg.grid_h) + 0.5) * (cfg.x_max - cfg.x_min) / cfg.grid_h
    ys = cfg.y_min + (np.arange(cfg.grid_w) + 0.5) * (cfg.y_max - cfg.y_min) / cfg.grid_w
    x, y = np.meshgrid(xs, ys, indexing="ij")
    # the car sweeps x in [6 - 2.3, 6 + 2 * 1.5 + 2.3] over 1.5 s
    car = np.hypot(np.maximum(np.maximum(3.7 - x, x - 11.3), 0), np.maximum(np.abs(y - 3.5) - 0.95, 0))
    cone = np.hypot(np.maximum(np.abs(x - 10.0) - 0.25, 0), np.maximum(np.abs(y - 3.5) - 0.25, 0))
    dynamic = car <= 0.8 + 0.15 * EGO_SPEED
    offroad = (y < -LANE / 2) | (y > LANE + LANE / 2)
    drivable = np.abs(y) <= LANE / 2 - 0.5
    return np.stack([dynamic, offroad, cone <= 0.5, drivable]).astype(np.float64)


def hand_smooth(masks: np.ndarray, sigma_m: float, cell_x: float, cell_y: float) -> np.ndarray:
    """Direct 2-D sum over a normalised Gaussian window of radius ceil(3 sigma) cells, indices clamped to the grid."""
    _, h, w = masks.shape
    sx, sy = sigma_m / cell_x, sigma_m / cell_y
    rx, ry = math.ceil(3 * sx), math.ceil(3 * sy)
    wx = {d: math.exp(-0.5 * (d / sx) ** 2) for d in range(-rx, rx + 1)}
    wy = {d: math.exp(-0.5 * (d / sy) ** 2) for d in range(-ry, ry + 1)}
    norm = sum(wx.values()) * sum(wy.values())
    out = np.zeros_like(masks)
    for i in range(h):
        for j in range(w):
            for di, a in wx.items():
                for dj, b in wy.items():
                    out[:, i, j] += a * b * masks[:, min(max(i + di, 0), h - 1), min(max(j + dj, 0), w - 1)]
    return out / norm


def test_style_free_target_is_the_hand_smoothed_neutral_mask_for_every_style():
    cfg = tiny_wote(**SMALL_FRAME, cost_target="style_free")
    masks = hand_masks(cfg)
    np.testing.assert_array_equal(cost_masks(straight_scene(), cfg), masks)
    expected = hand_smooth(masks, 1.5, 1.0, 1.0)
    for style in ((0.0, 0.0), (0.5, 0.5), (1.0, 1.0)):  # the argument and the scene's own style: both ignored
        np.testing.assert_allclose(cost_gt(straight_scene(style), cfg), expected, atol=1e-6)
        np.testing.assert_allclose(cost_gt(straight_scene(), cfg, np.array(style)), expected, atol=1e-6)
    target = cost_gt(straight_scene(), cfg)
    assert 0.0 <= target.min() and target.max() <= 1.0 and 0.1 < target[0][(target[0] > 0) & (target[0] < 1)].mean()


def test_styled_target_still_depends_on_the_style_and_stays_binary():
    cfg = tiny_wote(**SMALL_FRAME, cost_target="styled")
    conservative, aggressive = (cost_gt(straight_scene(), cfg, np.array(s)) for s in ((0.0, 0.0), (1.0, 1.0)))
    assert conservative[0].sum() > aggressive[0].sum() and set(np.unique(conservative)) <= {0.0, 1.0}


def test_style_free_batches_carry_the_binary_masks_the_evaluation_measures_against():
    cfg = tiny_wote(cost_target="style_free")
    batch, samples = preset_for(cfg).world().batch((1, 0, 0), 3)
    masks = np.stack([cost_masks(s.scene, cfg) for s in samples])
    np.testing.assert_array_equal(batch["cost_mask"].numpy(), masks)
    assert set(np.unique(masks)) <= {0.0, 1.0} and len(np.unique(batch["cost_gt"].numpy())) > 2
    assert "cost_mask" not in preset_for(tiny_wote(cost_target="styled")).world().batch((1, 0, 0), 1)[0]


def test_lagged_host_predicts_the_present_boxes_in_every_slot():
    cfg = tiny_wote(**SMALL_FRAME)
    scene = straight_scene()
    sem = semantic_raster(scene, cfg, cfg.grid_h, cfg.grid_w)
    present = np.isin(sem, (VEHICLE_ID, PEDESTRIAN_ID))  # the agents as the semantic raster draws them now
    lagged = future_occupancy(scene, cfg, cfg.grid_h, cfg.grid_w, "lagged")
    assert present.any() and all(np.array_equal(slot, present) for slot in lagged)
    oracle = future_occupancy(scene, cfg, cfg.grid_h, cfg.grid_w, "oracle")
    assert not np.array_equal(oracle[-1], present)  # the car moves 3 m in 1.5 s: the oracle sees it


def test_noisy_host_error_grows_with_the_horizon_and_is_seeded():
    cfg = tiny_wote(**SMALL_FRAME)
    scene = straight_scene()
    oracle = future_occupancy(scene, cfg, cfg.grid_h, cfg.grid_w, "oracle")
    noisy = [future_occupancy(scene, cfg, cfg.grid_h, cfg.grid_w, "noisy", np.random.default_rng(k)) for k in range(60)]
    mismatch = np.mean([np.abs(n - oracle).sum(axis=(1, 2)) for n in noisy], axis=0)  # per slot, over seeds
    assert mismatch[0] > 0 and mismatch[0] < mismatch[1] < mismatch[2]
    missed = np.mean([not n.any() for n in noisy])  # one agent: missed in every slot or in none
    assert 0.03 < missed < 0.35  # NOISY_MISS = 0.15
    again = future_occupancy(scene, cfg, cfg.grid_h, cfg.grid_w, "noisy", np.random.default_rng(3))
    np.testing.assert_array_equal(again, noisy[3])


def test_noisy_world_batches_are_deterministic_in_the_key():
    world = preset_for(tiny_wote(host_future="noisy")).world()
    a, b, c = world.batch((0, 0, 5), 2)[0], world.batch((0, 0, 5), 2)[0], world.batch((0, 0, 6), 2)[0]
    assert torch.equal(a["bev"], b["bev"]) and not torch.equal(a["bev"], c["bev"])
    oracle = preset_for(tiny_wote()).world().batch((0, 0, 5), 2)[0]
    assert torch.equal(oracle["cost_gt"], a["cost_gt"]) and not torch.equal(oracle["bev"], a["bev"])


def randomised(cfg) -> CostMapDecoder:
    """A decoder with every weight random (AdaFiLM's last layers start at zero, which would hide the conditioning)."""
    torch.manual_seed(0)
    decoder = CostMapDecoder(cfg)
    with torch.no_grad():
        for p in decoder.parameters():
            p.normal_(0.0, 0.5)
    return decoder.eval()


def decoder_inputs(cfg, seed: int):
    g = torch.Generator().manual_seed(seed)
    bev = torch.randn(2, cfg.bev_channels, cfg.grid_h, cfg.grid_w, generator=torch.Generator().manual_seed(9))
    return bev, torch.rand(2, cfg.style_dim, generator=g), torch.randn(2, 3, generator=g) * 5


def test_decoder_without_film_ignores_style_and_ego():
    with_film, without = randomised(tiny_wote()), randomised(tiny_wote(use_film=False))
    (bev, s1, e1), (_, s2, e2) = decoder_inputs(tiny_wote(), 1), decoder_inputs(tiny_wote(), 2)
    assert not torch.allclose(with_film(bev, s1, e1).cost_logits, with_film(bev, s2, e2).cost_logits)
    assert torch.equal(without(bev, s1, e1).cost_logits, without(bev, s2, e2).cost_logits)
    assert not any(k.startswith("film") for k in without.state_dict())


def test_decoder_without_style_is_the_styled_decoder_at_the_neutral_code():
    cfg = tiny_wote()
    styled, neutral_only = randomised(cfg), randomised(tiny_wote(use_style=False))
    neutral_only.load_state_dict(styled.state_dict())  # same parameters: only the style it is given differs
    (bev, s1, e1), (_, s2, _) = decoder_inputs(cfg, 1), decoder_inputs(cfg, 2)
    assert not torch.allclose(styled(bev, s1, e1).cost_logits, styled(bev, s2, e1).cost_logits)
    out1, out2 = neutral_only(bev, s1, e1).cost_logits, neutral_only(bev, s2, e1).cost_logits
    assert torch.equal(out1, out2)
    torch.testing.assert_close(out1, styled(bev, torch.full_like(s1, 0.5), e1).cost_logits)


def test_no_cost_loss_leaves_only_the_planning_losses():
    batch = preset_for(tiny_wote()).world().batch((0, 0, 0), 2)[0]
    torch.manual_seed(0)
    model = PlanS(tiny_wote()).eval()  # eval: no style dropout, so the two calls see the same style
    full = preset_for(model.cfg).losses(model, batch)
    for weight in (0.0, 0.5):
        model.cfg = tiny_wote(cost_loss_weight=weight)
        losses = preset_for(model.cfg).losses(model, batch)
        assert losses.keys() == (full.keys() if weight else {"plan_learned", "plan_residual"})
        for k, v in losses.items():
            torch.testing.assert_close(v, full[k] * (weight if k.startswith("cost") else 1.0))


@pytest.mark.parametrize("weight,changes", [(0.0, False), (1.0, True)])
def test_a_step_without_cost_loss_and_planning_loss_changes_nothing(tmp_path, weight, changes):
    cfg = tiny_wote(cost_loss_weight=weight, weight_decay=0.0)  # AdamW's decay would move weights without a loss
    path = train(cfg, TrainConfig(steps=2, batch_size=2, lr=1e-2, out=tmp_path, plan_weight=0.0))
    torch.manual_seed(0)  # train's seed: the same initial weights
    start, end = PlanS(cfg).state_dict(), load_checkpoint(path).state_dict()
    assert any(not torch.equal(start[k], end[k]) for k in start) == changes


@pytest.mark.parametrize("field", list(SWITCHES))
def test_each_switch_round_trips_through_the_config_dict_and_plans_train(tmp_path, field):
    cfg = tiny_wote(**{field: SWITCHES[field]})
    assert config_from_dict(cfg.to_dict()) == cfg and getattr(config_from_dict(cfg.to_dict()), field) == SWITCHES[field]
    small = [f"--set={k}={v}" for k, v in TINY_WOTE.items()]
    value = json.dumps(SWITCHES[field]).strip('"')
    run = ["--preset", "wote", "--steps", "2", "--batch-size", "2", "--out", str(tmp_path)]
    main([*run, *small, f"--set={field}={value}"])
    assert getattr(load_checkpoint(tmp_path / "wote.safetensors").cfg, field) == SWITCHES[field]
    assert json.loads((tmp_path / "wote.json").read_text())[field] == SWITCHES[field]


def test_a_config_saved_before_the_switches_loads_with_the_behaviour_it_was_trained_with():
    described = {k: v for k, v in WoteConfig().to_dict().items() if k not in SWITCHES}  # as saved before them
    cfg = config_from_dict(described)
    assert (cfg.cost_target, cfg.host_future, cfg.use_film, cfg.use_style, cfg.cost_loss_weight) == (
        "styled",  # the target every checkpoint before the switch was trained on, not today's default
        "oracle",
        True,
        True,
        1.0,
    )
    shipped = load_checkpoint(WEIGHTS / "wote.safetensors").cfg
    assert shipped.cost_target == json.loads((WEIGHTS / "wote.json").read_text()).get("cost_target", "styled")


def test_a_graph_without_film_keeps_the_service_inputs(tmp_path):
    """The exported learned scorer of a use_film=False checkpoint: the same inputs (names, dtypes, shapes, dim
    names) as the full model's in the service's engine, and ONNX Runtime agrees with torch."""
    specs = {}
    for use_film in (True, False):
        torch.manual_seed(0)
        model = PlanS(tiny_wote(use_film=use_film)).eval()
        path = export_graph(model, "learned", tmp_path / f"film_{use_film}.onnx", preset_metadata(model))
        specs[use_film] = Engine(path).inputs  # opening it runs the service's warm-up on its example feeds
        report = parity(model, "learned", path)
        assert report.errors and report.anchors_mismatched == 0
    assert specs[False] == specs[True] and list(specs[False]) == list(model.graphs["learned"].input_names)


@pytest.mark.parametrize(
    "item,named",
    [
        ("cost_target=foo", "cost_target"),
        ("host_future=perfect", "host_future"),
        ("use_film=maybe", "use_film"),
        ("cost_loss_weight=-1", "cost_loss_weight"),
    ],
)
def test_a_bad_switch_value_is_a_usage_error_naming_the_field_and_choices(tmp_path, capsys, item, named):
    with pytest.raises(SystemExit) as exc:
        main(["--preset", "wote", "--steps", "1", "--out", str(tmp_path), "--set", item])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and named in err and ("expected" in err)
    if named == "cost_target":
        assert "styled" in err and "style_free" in err


def test_style_free_maps_are_scored_against_the_binary_masks():
    cfg = tiny_wote(**SMALL_FRAME, cost_target="style_free")  # 1 m cells: smoothing by 1.5 m moves the 0.5 level
    torch.manual_seed(0)
    model = PlanS(cfg).eval()
    report = evaluate(model, scenes=2, seed=0, batch_size=2).report
    batch, _ = preset_for(cfg).world().batch((EVAL_SPLIT, 0, 0), 2)
    with torch.no_grad():
        probs = preset_for(cfg).cost_map(model, batch, model.graphs["style"](batch["history"])).numpy()
    for target, equal in (("cost_mask", True), ("cost_gt", False)):
        expected = map_metrics([probs], [batch[target].numpy()])
        assert (report["maps"]["learned"] == expected) == equal, target


def fake_report(score: float, ordered: float) -> dict:
    value = lambda v: {"value": v, "lo": v - 0.01, "hi": v + 0.01}  # noqa: E731
    head = {"score": value(score), "collision": value(0.1), "progress_m": value(14.0)}
    return {
        "scenes": 200,
        "seed": 0,
        "headline": {"learned": head},
        "calibration": {"learned": {"default_lambda": 8.0}},
        "style": {"ordered_share": ordered, "drivability_change_mean": 0.12},
        "maps": {"learned": {"dynamic": {"auroc": 0.96}}},
    }


def test_the_ablation_table_lists_each_run_with_its_intervals(tmp_path):
    for name, score in (("style_free", 0.4), ("no_style", 0.45)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "report.json").write_text(json.dumps(fake_report(score, 0.25)))
    shipped = tmp_path / "report.json"
    shipped.write_text(json.dumps(fake_report(0.53, 1.0)))
    ablation_main(["--shipped", str(shipped), "--dir", str(tmp_path)])
    rows = [line for line in (tmp_path / "README.md").read_text().splitlines() if line.startswith("| ")]
    assert [r.split(" | ")[0] for r in rows[1:]] == ["| shipped (seed 0)", "| style_free", "| no_style"]
    assert "0.400 [0.390, 0.410]" in rows[2] and "`--set cost_target=style_free`" in rows[2] and "0.250" in rows[2]
    assert json.loads((tmp_path / "ablations.json").read_text())["ablations"]["no_style"]["headline"]["score"][
        "value"
    ] == pytest.approx(0.45)
