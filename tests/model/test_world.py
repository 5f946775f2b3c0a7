"""The synthetic world: determinism, geometry against brute force, style in the history and the margins."""

import numpy as np
import pytest
import torch

from model.anchors import kmeans
from model.config import WoteConfig
from model.presets import preset_for
from model.style import kinematic_style_score
from model.world import sample_world
from model.world.expert import REGIMES, STOP_GAP, ego_history, expert_trajectory, host_reference
from model.world.host import HostEncoder, load_anchors
from model.world.raster import CENTERLINE, EGO_ID, ROAD, STATIC_OBJECT, WALKWAY, cost_gt, safety_margin, semantic_raster
from model.world.scene import CAR_HALF, CONE_HALF, STATIC, VEHICLE, Scene, box_distance, collisions
from tests.model.world_fixtures import tiny_resworld, tiny_wote


def straight_scene(boxes: list[list[float]], speed: float = 8.0, style=(0.5, 0.5)) -> Scene:
    """Two straight lanes (ego on the right one), 3.5 m wide, 2 m walkways."""
    return Scene(
        0.0,
        3.5,
        np.array([0.0, 3.5]),
        2.0,
        np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
        speed,
        np.asarray(style, dtype=np.float64),
    )


@pytest.mark.parametrize("make_cfg", [tiny_wote, tiny_resworld])
def test_batch_is_deterministic_in_its_key(make_cfg):
    cfg = make_cfg()
    a, _ = preset_for(cfg).world().batch((0, 3, 1), 2)
    b, _ = preset_for(cfg).world().batch((0, 3, 1), 2)
    c, _ = preset_for(cfg).world().batch((0, 3, 2), 2)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["bev"], c["bev"])


def test_box_distance_matches_brute_force_over_the_swept_footprint():
    rng = np.random.default_rng(0)
    box = np.array([[3.0, -2.0, 0.7, 2.0, 0.8, 4.0, 1]])
    t0, t1 = 0.5, 1.5
    # reference: dense points filling the swept rectangle, in float64
    u = np.linspace(box[0, 5] * t0 - box[0, 3], box[0, 5] * t1 + box[0, 3], 400)
    w = np.linspace(-box[0, 4], box[0, 4], 80)
    uu, ww = np.meshgrid(u, w)
    c, s = np.cos(box[0, 2]), np.sin(box[0, 2])
    fx, fy = box[0, 0] + uu * c - ww * s, box[0, 1] + uu * s + ww * c
    px, py = rng.uniform(-10, 20, 50), rng.uniform(-12, 10, 50)
    ref = np.sqrt((px[:, None] - fx.ravel()) ** 2 + (py[:, None] - fy.ravel()) ** 2).min(axis=1)
    got = box_distance(box, px, py, t0, t1)[0]
    outside = got > 0.05
    np.testing.assert_allclose(got[outside], ref[outside], atol=0.03)


def test_history_carries_the_scene_style_by_the_kinematic_score():
    rng = np.random.default_rng(1)
    style = np.array([0.3, 0.8])
    hist, ego = ego_history(rng, style, speed=9.0, length=8, dt=0.5)
    np.testing.assert_allclose(kinematic_style_score(torch.from_numpy(hist)[None], 0.5)[0].numpy(), style, atol=1e-9)
    np.testing.assert_allclose(hist[-1, :3], 0.0, atol=1e-12)  # ends at the origin, heading 0
    assert ego[0] == pytest.approx(hist[-1, 3]) and ego[2] == pytest.approx(hist[-1, 4])
    step = np.linalg.norm(np.diff(hist[:, :2], axis=0), axis=1)  # each step covers the mean speed times dt
    np.testing.assert_allclose(step, 0.5 * (hist[1:, 3] + hist[:-1, 3]) * 0.5, rtol=1e-9)


def test_safety_margin_grows_with_speed_and_shrinks_with_aggressiveness():
    cons, neut, aggr = (safety_margin(8.0, np.array(s)) for s in ((0, 0), (0.5, 0.5), (1, 1)))
    assert cons > neut > aggr > 0
    assert safety_margin(12.0, np.array([0.5, 0.5])) > neut
    scene = straight_scene([[15.0, 3.5, 0.0, 2.3, 0.95, 5.0, 1]])
    cfg = WoteConfig(cost_target="styled")  # the ablation whose target follows the scene's style
    areas = [cost_gt(scene, cfg, np.array(s))[0].sum() for s in ((0, 0), (0.5, 0.5), (1, 1))]
    assert areas[0] > areas[1] > areas[2] > 0


def test_semantic_raster_classes_at_hand_picked_cells():
    cfg = WoteConfig()
    scene = straight_scene([[20.0, 3.5, 0.0, 2.3, 0.95, 0.0, STATIC]])
    sem = semantic_raster(scene, cfg, 64, 128)  # cells 0.5 m x 0.5 m

    def at(x, y):
        return sem[int((x - cfg.x_min) / 0.5), int((y - cfg.y_min) / 0.5)]

    assert at(20.1, 3.6) == STATIC_OBJECT
    assert at(10.1, 0.1) == CENTERLINE
    assert at(10.1, 1.2) == ROAD
    assert at(10.1, -2.6) == WALKWAY  # right edge at -1.75, walkway 2 m
    assert at(10.1, 20.1) == 0
    assert at(0.1, 0.6) == EGO_ID


def lateral(scene: Scene, traj: np.ndarray) -> np.ndarray:
    """Offsets (T,) of poses from the ego lane's centreline y = k x^2 / 2 (the world's lane_offset)."""
    return traj[:, 1] - 0.5 * scene.curvature * traj[:, 0] ** 2


def test_expert_keeps_its_lane_on_a_free_road():
    go = expert_trajectory(straight_scene([], speed=8.0), 8, 0.5)
    assert go[-1, 0] > 30.0  # 8 m/s and accelerating for 4 s
    np.testing.assert_allclose(go[:, 1], 0.0)


def test_expert_changes_lane_around_a_blocker_when_the_next_lane_is_free():
    blocked = straight_scene([[20.0, 0.0, 0.0, *CAR_HALF, 0.0, STATIC]], speed=8.0)
    plan = expert_trajectory(blocked, 8, 0.5)
    assert abs(lateral(blocked, plan)[-1] - 3.5) < 1e-6  # ends on the left lane's centre
    assert plan[-1, 0] > 20.0  # drove past the blocker's position instead of stopping before it
    assert not collisions(blocked, plan, 0.5).any()


def test_expert_brakes_behind_a_blocker_when_the_next_lane_is_taken():
    boxes = [[20.0, 0.0, 0.0, *CAR_HALF, 0.0, STATIC], [4.0, 3.5, 0.0, *CAR_HALF, 8.0, VEHICLE]]  # a car alongside
    blocked = straight_scene(boxes, speed=8.0)
    stop = expert_trajectory(blocked, 8, 0.5)
    np.testing.assert_allclose(lateral(blocked, stop), 0.0)
    assert stop[-1, 0] <= 20.0 - CAR_HALF[0] - STOP_GAP + 1e-6
    assert not collisions(blocked, stop, 0.5).any()


def test_gap_acceptance_depends_on_style_a_conservative_expert_needs_the_larger_gap():
    boxes = [[20.0, 0.0, 0.0, *CAR_HALF, 0.0, STATIC], [14.0, 3.5, 0.0, *CAR_HALF, 4.0, VEHICLE]]  # a slow car ahead
    offsets = {}
    for name, style in (("conservative", (0.0, 0.0)), ("aggressive", (1.0, 1.0))):
        scene = straight_scene(boxes, speed=8.0, style=style)
        offsets[name] = lateral(scene, expert_trajectory(scene, 8, 0.5))[-1]
    assert abs(offsets["aggressive"] - 3.5) < 1e-6 and abs(offsets["conservative"]) < 1e-6


def test_expert_nudges_within_its_lane_around_a_cone_at_the_lane_side():
    cone = straight_scene([[15.0, -0.9, 0.0, *CONE_HALF, 0.0, STATIC]], speed=8.0)
    plan = expert_trajectory(cone, 8, 0.5)
    d = lateral(cone, plan)
    assert 0.2 < d[-1] <= 0.5 * 3.5 + 1e-6  # moved left, at most onto the lane line
    assert plan[-1, 0] > 25.0 and not collisions(cone, plan, 0.5).any()


def test_a_lane_change_on_a_curved_road_ends_on_the_curved_lane():
    k = 0.01
    car = [20.0, 0.5 * k * 400.0, float(np.arctan(k * 20.0)), *CAR_HALF, 0.0, STATIC]
    scene = Scene(k, 3.5, np.array([0.0, 3.5]), 2.0, np.array([car]), 8.0, np.array([0.5, 0.5]))
    plan = expert_trajectory(scene, 8, 0.5)
    assert abs(lateral(scene, plan)[-1] - 3.5) < 1e-6
    assert not collisions(scene, plan, 0.5).any()


def test_regimes_share_scenes_and_differ_only_in_how_often_the_host_is_blind():
    boxes = [[20.0, 0.0, 0.0, *CAR_HALF, 0.0, STATIC], [4.0, 3.5, 0.0, *CAR_HALF, 8.0, VEHICLE]]  # the expert brakes
    scene = straight_scene(boxes, speed=8.0)
    expert = expert_trajectory(scene, 8, 0.5)
    n, blind = 400, {}
    for regime, share in REGIMES.items():
        refs = [host_reference(np.random.default_rng(i), scene, expert, 0.5, share) for i in range(n)]
        blind[regime] = np.array([r[-1, 0] > 20.0 - CAR_HALF[0] for r in refs])  # drove into the blocker
        half_width = 4.0 * np.sqrt(share * (1 - share) / n)  # four binomial standard errors
        assert abs(blind[regime].mean() - share) < half_width, (regime, blind[regime].mean())
    assert not (blind["navsim"] & ~blind["stress"]).any()  # the same draw decides: navsim's blind are stress's too
    a = sample_world(np.random.default_rng([5, 1]), WoteConfig(), 8, regime="stress")
    b = sample_world(np.random.default_rng([5, 1]), WoteConfig(), 8, regime="navsim")
    np.testing.assert_array_equal(a.expert, b.expert)
    np.testing.assert_array_equal(a.scene.boxes, b.scene.boxes)


def test_kmeans_recovers_well_separated_centres():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = torch.cat([c + 0.1 * torch.randn(50, 2, generator=g) for c in centres])
    found = kmeans(x, 3, 20, torch.Generator().manual_seed(1))
    d = torch.cdist(centres, found).min(dim=1).values
    assert (d < 0.1).all()


def test_shipped_anchors_have_the_contract_shape_and_reject_other_sizes():
    anchors = load_anchors(WoteConfig())
    assert anchors.shape == (256, 8, 2) and torch.isfinite(anchors).all()
    assert (anchors[:, :, 0] >= -1e-6).all()  # lane following never reverses
    with pytest.raises(ValueError, match="num_anchors|config needs"):
        load_anchors(WoteConfig(num_anchors=16))


def test_host_encoder_is_frozen_and_resolution_free():
    a, b = HostEncoder(tiny_wote()), HostEncoder(tiny_wote(grid_h=32, grid_w=32))
    assert torch.equal(a.proj, b.proj)
    sem = torch.ones(1, 32, 32, dtype=torch.uint8)
    occ = torch.zeros(1, 3, 16, 16)
    bev = a(sem, occ, torch.Generator().manual_seed(0))
    assert bev.shape == (1, 8, 16, 16) and not bev.requires_grad


def test_native_scores_prefer_anchors_near_the_hosts_plan():
    cfg = tiny_wote()
    b, samples = preset_for(cfg).world().batch((1, 0, 0), 3)
    ref = torch.from_numpy(np.stack([s.reference for s in samples])).float()
    dist = torch.linalg.vector_norm(b["anchors"] - ref[:, None], dim=-1).mean(dim=-1)
    # the score is -distance plus small noise: the best-scored anchor is among the few nearest
    best = b["scores"].argmax(dim=1)
    rank = (dist < dist.gather(1, best[:, None])).sum(dim=1)
    assert (rank < 10).all()
    assert sample_world(np.random.default_rng(0), cfg, history_len=8).expert.shape == (cfg.horizon, 2)
