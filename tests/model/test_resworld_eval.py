"""resworld's evaluation: box collisions against hand-computed geometry, the headline's intervals and paired
difference, the both-beats-neither goal, and the auxiliary style head."""

import math

import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint, save_checkpoint
from model.metrics.measures import both_beats_neither, box_collisions, horizon_headline, horizon_metrics
from model.presets import PlanS, preset_for
from model.world import WorldSample
from model.world.scene import EGO_HALF, STATIC, VEHICLE, Scene
from tests.model.world_fixtures import tiny_resworld

DT = 0.5
EGO_LEN, EGO_WID = 2.3, 0.95  # the ego's half length and half width (m), as the wote driving metrics use
CONE = 0.25  # half size of a square cone (m)


def scene(*boxes: list[float]) -> Scene:
    """A straight three-lane road with the given boxes (x, y, heading, half_len, half_wid, speed, kind)."""
    arr = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return Scene(0.0, 3.5, np.array([-3.5, 0.0, 3.5]), 2.0, arr, 8.0, np.array([0.5, 0.5]))


def cone(x: float, y: float) -> list[float]:
    return [x, y, 0.0, CONE, CONE, 0.0, STATIC]


def straight(speed: float = 4.0, steps: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Poses (1, T, 2) driving along +x at `speed` from the origin, and the pose dt before now."""
    xs = speed * DT * np.arange(1, steps + 1)
    return np.stack([xs, np.zeros(steps)], axis=-1)[None], np.array([-speed * DT, 0.0])


def test_the_ego_size_is_the_wote_metrics_one():
    assert EGO_HALF == (EGO_LEN, EGO_WID)


def test_a_box_just_touching_the_front_collides_and_one_just_apart_does_not():
    trajs, previous = straight()  # poses at x = 2, 4, ..., 12; the ego's front at pose 2 (x = 6) is at 8.3
    front = 6.0 + EGO_LEN + CONE
    touching = box_collisions(scene(cone(front - 1e-9, 0.0)), trajs, previous, DT)[0]
    apart = box_collisions(scene(cone(front + 1e-6, 0.0)), trajs, previous, DT)[0]
    # the cone spans [8.3, 8.8]: inside the ego's [x - 2.3, x + 2.3] at x = 6 (just), 8, 10, behind it at 12
    assert touching.tolist() == [False, False, True, True, True, False]
    assert apart.tolist() == [False, False, False, True, True, False]


def test_a_box_just_beside_the_ego_touches_its_side_only_while_alongside():
    trajs, previous = straight()
    side = EGO_WID + CONE
    beside = box_collisions(scene(cone(6.0, side - 1e-9)), trajs, previous, DT)[0]
    # alongside while |x - 6| <= 2.3 + 0.25: the poses at x = 4, 6, 8
    assert beside.tolist() == [False, True, True, True, False, False]
    assert not box_collisions(scene(cone(6.0, side + 1e-6)), trajs, previous, DT).any()


def test_the_box_turns_with_the_direction_of_travel():
    """Driving at 45 degrees, a cone just touches the box's front at pose (3, 3); a box kept along +x would miss
    it by 1.88 - 1.2 = 0.68 m sideways, and the old point test (within 1.05 m of the centre) too."""
    c = math.sqrt(0.5)
    trajs = np.stack([np.arange(1.0, 7.0)] * 2, axis=-1)[None]  # (1, 1), (2, 2), ..., (6, 6)
    reach = EGO_LEN + CONE * 2 * c  # the ego's half length plus the cone's half extent along the diagonal
    ahead = 3.0 + (reach - 1e-9) * c
    hits = box_collisions(scene(cone(ahead, ahead)), trajs, np.array([-1.0, -1.0]), DT)[0]
    assert hits.tolist() == [False, False, True, True, True, True]
    farther = 3.0 + (reach + 1e-6) * c
    assert not box_collisions(scene(cone(farther, farther)), trajs, np.array([-1.0, -1.0]), DT)[0, 2]


def test_a_stopped_ego_is_hit_by_an_agent_that_drives_into_it():
    """A car 7 m ahead comes at 2 m/s: the gap between the boxes, 7 - 2 t - 4.6, closes between 1.0 and 1.5 s."""
    car = [7.0, 0.0, math.pi, EGO_LEN, EGO_WID, 2.0, VEHICLE]
    stopped = np.zeros((1, 6, 2))
    hits = box_collisions(scene(car), stopped, np.zeros(2), DT)[0]
    assert hits.tolist() == [False, False, True, True, True, True]
    sample = sample_at(scene(car), stopped[0], np.zeros(2))
    m = horizon_metrics([sample], stopped, np.zeros((1, 2)), DT)
    assert (m["collision_1s"][0], m["collision_2s"][0], m["collision_3s"][0]) == (False, True, True)


def test_a_stopped_ego_keeps_the_heading_it_drove_with():
    """Standing still from the start the box faces +x: a cone 1.25 m to its left misses it. Having stopped after
    driving along +y, the box keeps facing +y and reaches 2.3 m to the left: the same cone is hit."""
    stopped = np.zeros((1, 6, 2))
    left = scene(cone(0.0, EGO_WID + CONE + 0.05))
    assert not box_collisions(left, stopped, np.zeros(2), DT).any()
    assert box_collisions(left, stopped, np.array([0.0, -1.0]), DT).all()


def test_a_scene_without_agents_has_no_collision():
    trajs, previous = straight()
    empty = scene()
    assert box_collisions(empty, trajs, previous, DT).tolist() == [[False] * 6]
    m = horizon_metrics([sample_at(empty, trajs[0] + [3.0, 4.0], previous)], trajs, previous[None], DT)
    assert not any(m[f"collision_{s}s"][0] for s in (1, 2, 3))
    assert [m[f"l2_{s}s"][0] for s in (1, 2, 3)] == pytest.approx([5.0, 5.0, 5.0])  # the 3-4-5 offset


def sample_at(sc: Scene, expert: np.ndarray, previous: np.ndarray) -> WorldSample:
    history = np.zeros((4, 5))
    history[-2, :2] = previous
    return WorldSample(sc, history, np.zeros(3), expert, expert)


def test_the_headline_holds_means_with_intervals_and_the_paired_difference():
    rng = np.random.default_rng(0)
    neither = {"collision_3s": rng.random(50) < 0.4, "l2_3s": rng.uniform(0.0, 20.0, 50)}
    both = {"collision_3s": neither["collision_3s"].copy(), "l2_3s": neither["l2_3s"] - 0.1}
    h = horizon_headline({"both": both, "neither": neither, "host plan": neither}, "both", "neither")
    assert list(h) == ["both", "neither", "host plan", "both - neither"]
    for row in h.values():
        assert all(r["lo"] <= r["value"] <= r["hi"] for r in row.values())
    assert h["neither"]["l2_3s"]["value"] == pytest.approx(neither["l2_3s"].mean())
    assert h["neither"]["l2_3s"]["hi"] - h["neither"]["l2_3s"]["lo"] > 1.0  # the scenes spread 0..20 m
    diff = h["both - neither"]
    # the same shift in every scene: paired, the interval shrinks to the shift itself
    assert (diff["l2_3s"]["value"], diff["l2_3s"]["lo"], diff["l2_3s"]["hi"]) == pytest.approx((-0.1,) * 3)
    assert (diff["collision_3s"]["lo"], diff["collision_3s"]["hi"]) == (0.0, 0.0)
    assert "both - neither" not in horizon_headline({"both": both, "host plan": neither}, "both", "neither")


def test_both_beats_neither_only_with_its_interval_below_zero():
    base = np.zeros(40, dtype=bool)
    worse = base.copy()
    worse[:12] = True  # neither collides in 12 of 40 scenes where both does not
    fewer = horizon_headline({"both": {"collision_3s": base}, "neither": {"collision_3s": worse}}, "both", "neither")
    goal = both_beats_neither(fewer, "both", "neither")
    assert goal["value"] == pytest.approx(-12 / 40) and goal["interval"][1] < 0 and goal["met"]
    one = worse.copy()
    one[:11] = False  # a single scene's difference: its interval reaches 0
    close = horizon_headline({"both": {"collision_3s": base}, "neither": {"collision_3s": one}}, "both", "neither")
    assert not both_beats_neither(close, "both", "neither")["met"]
    missing = both_beats_neither(horizon_headline({"both": {"collision_3s": base}}, "both", "neither"), "both", "x")
    assert missing["value"] is None and not missing["met"]


def test_the_style_aux_head_is_trained_saved_and_left_out_of_the_graph(tmp_path):
    cfg = tiny_resworld(style_aux_weight=0.5)
    torch.manual_seed(0)
    model, preset = PlanS(cfg), preset_for(cfg)
    batch, _ = preset.world().batch((0, 0, 0), 3)
    head = model.graphs["style"].aux_head
    torch.nn.init.zeros_(head.weight), torch.nn.init.zeros_(head.bias)
    losses = preset.losses(model, batch)
    target = style_of(batch["history"].double().numpy(), cfg.dt)
    assert losses["style_aux"].item() == pytest.approx(0.5 * (target**2).sum(-1).mean(), rel=1e-5)
    torch.nn.init.ones_(head.weight)  # a zero head passes no gradient back
    preset.losses(model, batch)["style_aux"].backward()
    assert model.graphs["style"].encoder.gru.weight_hh_l0.grad.abs().sum() > 0  # it reaches the GRU
    code = model.graphs["style"](batch["history"])
    assert torch.equal(code, model.graphs["style"].encoder(batch["history"]))  # forward: the code, no head
    loaded = load_checkpoint(save_checkpoint(model, tmp_path / "aux.safetensors"))
    assert torch.equal(loaded.graphs["style"].aux_head.bias, head.bias)
    plain = PlanS(tiny_resworld())
    assert not hasattr(plain.graphs["style"], "aux_head") and set(preset_for(plain.cfg).losses(plain, batch)) == {
        "cost",
        "plan",
    }


def style_of(history: np.ndarray, dt: float) -> np.ndarray:
    """The kinematic style score in float64, written out: rms acceleration and rms lateral acceleration / 2."""
    dpsi = np.angle(np.exp(1j * np.diff(history[..., 2], axis=1)))
    lat = 0.5 * (history[:, 1:, 3] + history[:, :-1, 3]) * dpsi / dt
    rms = [np.sqrt((x * x).mean(axis=1)) / 2.0 for x in (history[..., 4], lat)]
    return np.clip(np.stack(rms, axis=-1), 0.0, 1.0)


def test_resworld_without_cost_loss_keeps_only_the_planning_loss():
    cfg = tiny_resworld()
    batch = preset_for(cfg).world().batch((0, 0, 0), 2)[0]
    torch.manual_seed(0)
    model = PlanS(cfg).eval()  # eval: no style dropout, so every call sees the same style
    full = preset_for(cfg).losses(model, batch)
    for weight in (0.0, 0.5):
        model.cfg = tiny_resworld(cost_loss_weight=weight)
        losses = preset_for(model.cfg).losses(model, batch)
        assert losses.keys() == (full.keys() if weight else {"plan"})
        for k, v in losses.items():
            torch.testing.assert_close(v, full[k] * (weight if k == "cost" else 1.0))
