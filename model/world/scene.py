"""Procedural driving scenes in the ego frame (x forward, y left, metres): a curved multi-lane road
with walkways, static obstacles and moving agents. Pure geometry in numpy; rasters live in raster.py."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.config import PlanSConfig

STATIC, VEHICLE, PEDESTRIAN = 0, 1, 2
EGO_HALF = (2.3, 0.95)  # ego half length, half width (m)
CAR_HALF = (2.3, 0.95)
CONE_HALF = (0.25, 0.25)
BARRIER_HALF = (0.3, 1.2)
PED_HALF = (0.3, 0.3)
MAX_CURVATURE = 0.012  # 1/m: radius >= 83 m
P_BLOCKER = 0.3  # a static obstacle in the ego lane ahead
P_LEAD = 0.3  # a slow vehicle in the ego lane ahead
P_CROSSING = 0.2  # a pedestrian crossing the road ahead
SPEED_RANGE = (2.0, 14.0)  # ego speed now, m/s
SEEN_DECEL = 3.0  # m/s^2: what blocks the ego lane appears where stopping for it needs no more than this
SEEN_GAP = 3.0 + 2 * EGO_HALF[0]  # m added to that stopping distance (the expert's stop gap, two half lengths)
CORRIDOR_ROOM = 0.5  # m beyond the ego's half width, each side, that a box must keep to be out of the ego's way


@dataclass(frozen=True)
class Scene:
    """One scene: road geometry, boxes (N, 7) = (x, y, heading, half_len, half_wid, speed, kind), ego speed and
    style."""

    curvature: float  # the ego lane's centreline is y = curvature * x^2 / 2
    lane_width: float
    lane_offsets: np.ndarray  # (n_lanes,) lateral offsets of lane centres from the ego lane
    walk_width: float
    boxes: np.ndarray  # (N, 7)
    speed: float  # ego speed now, m/s
    style: np.ndarray  # (2,) (s_lon, s_lat) in [0, 1]: the style the history was driven with

    @property
    def road_left(self) -> float:
        return float(self.lane_offsets.max() + 0.5 * self.lane_width)

    @property
    def road_right(self) -> float:
        return float(self.lane_offsets.min() - 0.5 * self.lane_width)


def lane_offset(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Lateral offset of points from the ego lane's centreline (a vertical shift of the curve)."""
    return y - 0.5 * scene.curvature * x * x


def in_ego_corridor(curvature: float, boxes: np.ndarray, x: np.ndarray, y: np.ndarray, offset=0.0) -> np.ndarray:
    """True where boxes (N, 7), placed at (x, y), reach into the ego's corridor (its half width plus CORRIDOR_ROOM)
    around the lateral `offset` from the ego lane's centreline, given each box's heading against the road."""
    reach = np.abs(np.sin(boxes[:, 2] - np.arctan(curvature * x))) * boxes[:, 3] + boxes[:, 4]  # lateral half extent
    return np.abs(y - 0.5 * curvature * x * x - offset) - reach < EGO_HALF[1] + CORRIDOR_ROOM


def on_road(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True where the point lies on the road surface."""
    d = lane_offset(scene, x, y)
    return (d >= scene.road_right) & (d <= scene.road_left)


def box_distance(boxes: np.ndarray, x: np.ndarray, y: np.ndarray, t0: float = 0.0, t1: float = 0.0) -> np.ndarray:
    """Distance (N, *P) from points (*P) to each box's footprint swept along its heading from time t0 to t1
    (0 inside)."""
    bx, by, h, hl, hw, v = (boxes[:, i].reshape(-1, *([1] * x.ndim)) for i in range(6))
    dx, dy = x[None] - bx, y[None] - by
    u = dx * np.cos(h) + dy * np.sin(h)  # along the heading
    w = -dx * np.sin(h) + dy * np.cos(h)
    du = np.maximum(np.maximum((v * t0 - hl) - u, u - (v * t1 + hl)), 0.0)
    dw = np.maximum(np.abs(w) - hw, 0.0)
    return np.hypot(du, dw)


def _box(
    scene_k: float,
    x: float,
    offset: float,
    half: tuple[float, float],
    speed: float,
    kind: int,
    heading: float | None = None,
) -> list[float]:
    """A box at arc position x and lane offset, heading along the road unless given."""
    psi = np.arctan(scene_k * x) if heading is None else heading
    return [x, offset + 0.5 * scene_k * x * x, psi, half[0], half[1], speed, kind]


def sample_boxes(
    rng: np.random.Generator,
    k: float,
    offsets: np.ndarray,
    lane_w: float,
    walk_w: float,
    speed: float,
    cfg: PlanSConfig,
) -> np.ndarray:
    """Parked cars, cones, barriers, vehicles and pedestrians, with the occasional blocker in the ego lane."""
    lo, hi = cfg.x_min, cfg.x_max
    right, left = offsets.min() - 0.5 * lane_w, offsets.max() + 0.5 * lane_w
    others = offsets[offsets != 0.0]
    boxes: list[list[float]] = []
    for _ in range(rng.integers(0, 4)):  # parked cars at a road edge
        edge = right + 1.0 if rng.random() < 0.5 else left - 1.0
        boxes.append(_box(k, rng.uniform(lo, hi), edge, CAR_HALF, 0.0, STATIC))
    for _ in range(rng.integers(0, 4)):  # cones and barriers off the ego lane
        lane = rng.choice(others) if len(others) else right - 0.5
        half = CONE_HALF if rng.random() < 0.6 else BARRIER_HALF
        boxes.append(_box(k, rng.uniform(lo, hi), lane + rng.uniform(-1.0, 1.0), half, 0.0, STATIC))
    near = max(8.0, speed * speed / (2.0 * SEEN_DECEL) + SEEN_GAP)  # a hazard nearer than this is a crash already
    ahead = (near, hi - 2.0)  # where hazards in the ego lane are placed (when seen): in time, inside the grid
    seen = near < hi - 2.0
    if rng.random() < P_BLOCKER and seen:  # something stands in the ego lane ahead
        half = (CAR_HALF, BARRIER_HALF, CONE_HALF)[rng.integers(0, 3)]
        boxes.append(_box(k, rng.uniform(*ahead), rng.uniform(-0.6, 0.6), half, 0.0, STATIC))
    for _ in range(rng.integers(1, 5)):  # traffic in the other lanes
        if len(others):
            boxes.append(
                _box(
                    k,
                    rng.uniform(lo, hi),
                    rng.choice(others) + rng.uniform(-0.3, 0.3),
                    CAR_HALF,
                    rng.uniform(0.0, 10.0),
                    VEHICLE,
                )
            )
    if rng.random() < P_LEAD and seen:  # a slow vehicle ahead in the ego lane
        boxes.append(
            _box(k, rng.uniform(*ahead), rng.uniform(-0.3, 0.3), CAR_HALF, rng.uniform(0.0, 0.6 * speed), VEHICLE)
        )
    for _ in range(rng.integers(0, 5)):  # pedestrians walking along the walkways
        side = right - 0.5 * walk_w if rng.random() < 0.5 else left + 0.5 * walk_w
        direction = 0.0 if rng.random() < 0.5 else np.pi
        x = rng.uniform(lo, hi)
        boxes.append(_box(k, x, side, PED_HALF, rng.uniform(0.8, 1.6), PEDESTRIAN, np.arctan(k * x) + direction))
    if rng.random() < P_CROSSING and seen:  # a pedestrian crossing ahead, from one walkway to the other
        from_right = rng.random() < 0.5
        start = (right - 0.3 if from_right else left + 0.3) - rng.uniform(0.0, 2.0) * (1 if from_right else -1)
        boxes.append(
            _box(
                k,
                rng.uniform(*ahead),
                start,
                PED_HALF,
                rng.uniform(1.0, 1.6),
                PEDESTRIAN,
                np.pi / 2 if from_right else -np.pi / 2,
            )
        )
    arr = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    near_ego = box_distance(arr, np.zeros(1), np.zeros(1))[:, 0] < EGO_HALF[0] + 1.0
    in_lane = in_ego_corridor(k, arr, arr[:, 0], arr[:, 1])
    unseen = in_lane & (arr[:, 0] - arr[:, 3] > 0.0) & (arr[:, 0] - arr[:, 3] < near)  # too close to stop for
    return arr[~near_ego & ~unseen]


def sample_scene(rng: np.random.Generator, cfg: PlanSConfig, speed: float, style: np.ndarray) -> Scene:
    """A random road and its boxes around an ego driving at `speed` with `style`."""
    k = 0.0 if rng.random() < 0.3 else rng.uniform(-MAX_CURVATURE, MAX_CURVATURE)
    lane_w = rng.uniform(3.2, 3.8)
    n_lanes = int(rng.integers(2, 4))
    offsets = (np.arange(n_lanes) - rng.integers(0, n_lanes)) * lane_w
    walk_w = rng.uniform(1.5, 3.0)
    boxes = sample_boxes(rng, k, offsets.astype(np.float64), lane_w, walk_w, speed, cfg)
    return Scene(
        k, lane_w, offsets.astype(np.float64), walk_w, boxes, float(speed), np.asarray(style, dtype=np.float64)
    )


def collisions(scene: Scene, traj: np.ndarray, dt: float, radius: float = EGO_HALF[1] + 0.1) -> np.ndarray:
    """(..., T) True where pose t of trajectories (..., T, 2) at times (t+1)*dt comes within `radius` of a box."""
    hit = np.zeros(traj.shape[:-1], dtype=bool)
    for t in range(traj.shape[-2]):
        time = (t + 1) * dt
        d = box_distance(scene.boxes, traj[..., t, 0], traj[..., t, 1], time, time)  # (N, ...)
        hit[..., t] = (d < radius).any(axis=0) if len(scene.boxes) else False
    return hit


def offroad(scene: Scene, traj: np.ndarray) -> np.ndarray:
    """(..., T) True where a pose of trajectories (..., T, 2) leaves the road surface."""
    return ~on_road(scene, traj[..., 0], traj[..., 1])
