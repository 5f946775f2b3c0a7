"""The NAVSIM-like driving metrics (model.metrics.driving) against hand cases and a brute-force polygon test."""

import numpy as np
import pytest

from model.metrics.driving import (
    COLUMNS,
    MIN_PROGRESS_M,
    STATIC_COLLISION,
    best_safe_progress,
    box_corners,
    boxes_overlap,
    candidate_metrics,
    comfort,
    drivable_area_compliance,
    no_at_fault_collisions,
    pdm_scores,
    time_to_collision_ok,
)
from model.world.scene import EGO_HALF, PEDESTRIAN, STATIC, VEHICLE, Scene

DT = 0.5
STILL = np.zeros(2)  # the ego stood still for the last history step


def scene(boxes=(), lane_width=3.5, offsets=(0.0, 3.5)) -> Scene:
    arr = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return Scene(0.0, lane_width, np.asarray(offsets, dtype=np.float64), 2.0, arr, 10.0, np.full(2, 0.5))


def straight(speed: float, steps: int = 8, accel: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses (1, T, 2) along x at `speed` with constant `accel`, and the pose DT before now on the same motion."""
    t = np.arange(-1, steps + 1) * DT
    x = speed * t + 0.5 * accel * t * t
    poses = np.stack([x, np.zeros_like(x)], -1)
    return poses[None, 2:], poses[0]


def test_boxes_that_just_touch_overlap_and_boxes_just_apart_do_not():
    ego = np.array([0.0, 0.0, 0.0, 2.0, 1.0])
    assert boxes_overlap(ego, np.array([4.0, 0.0, 0.0, 2.0, 1.0]))  # faces meet at x = 2
    assert not boxes_overlap(ego, np.array([4.01, 0.0, 0.0, 2.0, 1.0]))
    # a unit square turned 45 degrees: its corner sits sqrt(2) ahead of its centre
    assert boxes_overlap(ego, np.array([2.0 + np.sqrt(2) - 1e-9, 0.0, np.pi / 4, 1.0, 1.0]))
    assert not boxes_overlap(ego, np.array([2.0 + np.sqrt(2) + 0.01, 0.0, np.pi / 4, 1.0, 1.0]))
    # corner to corner along the diagonal: separated on the turned box's axis although the bounding boxes overlap
    assert not boxes_overlap(ego, np.array([2.9, 1.9, np.pi / 4, 0.5, 0.5]))


def _segments_cross(p, q, r, s) -> bool:
    def d(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    return d(p, q, r) != d(p, q, s) and d(r, s, p) != d(r, s, q)


def _inside(point, poly) -> bool:
    edges, rel = np.roll(poly, -1, axis=0) - poly, point - poly
    signs = np.sign(edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0])
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


def test_separating_axis_agrees_with_edge_crossing_and_containment_on_random_boxes():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(-4, 4, (400, 2)), rng.uniform(-np.pi, np.pi, 400), rng.uniform(0.2, 3, (400, 2))])
    b = np.column_stack([rng.uniform(-4, 4, (400, 2)), rng.uniform(-np.pi, np.pi, 400), rng.uniform(0.2, 3, (400, 2))])
    got = boxes_overlap(a, b)
    for i in range(400):
        pa, pb = (box_corners(np.array(x[0]), np.array(x[1]), np.array(x[2]), x[3], x[4]) for x in (a[i], b[i]))
        cross = any(_segments_cross(pa[j], pa[(j + 1) % 4], pb[k], pb[(k + 1) % 4]) for j in range(4) for k in range(4))
        ref = cross or _inside(pa[0], pb) or _inside(pb[0], pa)
        assert got[i] == ref, i
    assert 50 < got.sum() < 350  # both outcomes are exercised


def test_the_ego_footprint_collides_where_a_point_would_not():
    trajs, previous = straight(10.0, steps=4)  # poses at x = 5, 10, 15, 20

    def cone(y, kind):
        return [10.5, y, 0.0, 0.25, 0.25, 0.0, kind]

    # the cone's inner edge 0.85 m from the path: inside the ego's 0.95 m half width
    assert no_at_fault_collisions(scene([cone(1.1, STATIC)]), trajs, previous, DT)[0] == STATIC_COLLISION
    assert no_at_fault_collisions(scene([cone(1.1, VEHICLE)]), trajs, previous, DT)[0] == 0.0
    assert no_at_fault_collisions(scene([cone(1.25, STATIC)]), trajs, previous, DT)[0] == 1.0  # 5 cm clear


def test_a_stopped_ego_makes_no_progress_is_not_at_fault_and_keeps_ttc():
    trajs = np.zeros((1, 8, 2))
    walker = [1.0, -3.0, np.pi / 2, 0.3, 0.3, 1.5, PEDESTRIAN]  # walks into the standing ego
    s = scene([walker])
    assert no_at_fault_collisions(s, trajs, STILL, DT)[0] == 1.0
    assert time_to_collision_ok(s, trajs, STILL, DT)[0]
    assert comfort(trajs, STILL, DT)[0]
    table = candidate_metrics(s, trajs, STILL, DT)
    assert table["progress_m"][0] == 0.0
    assert pdm_scores(table, best=20.0)["ego_progress"][0] == 0.0


def test_a_scene_without_agents_has_no_collision_and_full_ttc():
    trajs, previous = straight(10.0)
    s = scene()
    assert no_at_fault_collisions(s, trajs, previous, DT)[0] == 1.0
    assert time_to_collision_ok(s, trajs, previous, DT)[0]
    assert drivable_area_compliance(s, trajs, previous, DT)[0]


def test_ttc_sees_an_obstacle_within_one_second_at_constant_velocity():
    trajs, previous = straight(10.0, steps=2)  # last pose x = 10, front bumper at 12.3, 22.3 m one second later
    near = scene([[18.0, 0.0, 0.0, 0.25, 0.25, 0.0, STATIC]])
    far = scene([[23.0, 0.0, 0.0, 0.25, 0.25, 0.0, STATIC]])
    assert no_at_fault_collisions(near, trajs, previous, DT)[0] == 1.0
    assert not time_to_collision_ok(near, trajs, previous, DT)[0]
    assert time_to_collision_ok(far, trajs, previous, DT)[0]


def test_a_faster_car_from_behind_is_not_the_egos_fault():
    trajs, previous = straight(5.0, steps=4)
    chaser = scene([[-5.5, 0.0, 0.0, 2.3, 0.95, 6.0, VEHICLE]])  # closes 1 m/s on the ego's rear: contact at 0.9 s
    assert no_at_fault_collisions(chaser, trajs, previous, DT)[0] == 1.0
    assert time_to_collision_ok(chaser, trajs, previous, DT)[0]


def test_drivable_area_counts_the_box_corners():
    trajs, previous = straight(10.0)
    exact = scene(lane_width=2 * EGO_HALF[1], offsets=(0.0,))  # the road is exactly as wide as the ego
    assert drivable_area_compliance(exact, trajs, previous, DT)[0]
    narrow = scene(lane_width=2 * EGO_HALF[1] - 0.01, offsets=(0.0,))
    assert not drivable_area_compliance(narrow, trajs, previous, DT)[0]


@pytest.mark.parametrize(("accel", "ok"), [(0.0, True), (2.0, True), (2.5, False), (-4.0, True), (-4.1, False)])
def test_comfort_holds_navsims_longitudinal_acceleration_bounds(accel, ok):
    trajs, previous = straight(12.0, steps=4, accel=accel)  # 4 poses: stays above zero speed at -4.1 m/s^2
    assert comfort(trajs, previous, DT)[0] == ok


def test_a_jerky_trajectory_fails_comfort():
    trajs, previous = straight(10.0, steps=8)
    jerky = trajs.copy()
    jerky[0, 4:, 0] = jerky[0, 3, 0]  # drives at 10 m/s, then stands still from one pose to the next
    assert comfort(trajs, previous, DT)[0]
    assert not comfort(jerky, previous, DT)[0]
    # a swerve: 1 m left and back within a second, far beyond the yaw-rate bound at 10 m/s
    swerve = trajs.copy()
    swerve[0, 2, 1] = 1.0
    assert not comfort(swerve, previous, DT)[0]


def test_pdm_score_is_navsims_product_and_weighted_average_by_hand():
    table = {
        "no_at_fault_collisions": np.array([1.0, 0.5, 1.0]),
        "drivable_area_compliance": np.array([1.0, 1.0, 0.0]),
        "progress_m": np.array([10.0, 20.0, 20.0]),
        "time_to_collision_within_bound": np.array([1.0, 0.0, 1.0]),
        "comfort": np.array([0.0, 1.0, 1.0]),
    }
    out = pdm_scores(table, best=20.0)
    assert list(out)[: len(COLUMNS)] == list(COLUMNS)
    np.testing.assert_allclose(out["ego_progress"], [0.5, 1.0, 1.0])
    np.testing.assert_allclose(out["score"], [(5 * 0.5 + 5 + 0) / 12, 0.5 * (5 + 0 + 2) / 12, 0.0])
    assert best_safe_progress(table) == 10.0  # the collision and the off-road candidate are not safe
    np.testing.assert_allclose(pdm_scores(table, best=MIN_PROGRESS_M - 0.1)["ego_progress"], 1.0)
