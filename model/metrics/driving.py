"""NAVSIM-like driving metrics of ego trajectories in a synthetic scene, as plain numpy (docs/world.md):
no at-fault collision (oriented boxes, separating-axis test), drivable-area compliance, ego progress,
time to collision within a bound, comfort, and the PDMS-like score that combines them as NAVSIM's PDMS does.

Every function scores many candidate trajectories (A, T, 2) of one scene at once, so the metrics of every
anchor are computed once per scene and any selection (native, rule, learned, residual, any lambda) is an
index into them; ego progress is normalised by the best progress among the scene's safe anchors, as NAVSIM
normalises by the best of its safe proposals."""

from __future__ import annotations

import numpy as np

from model.world.scene import EGO_HALF, STATIC, Scene, on_road

STOPPED_SPEED = 0.05  # m/s: a collision while the ego stands still is not its fault (NAVSIM's threshold)
STATIC_COLLISION = 0.5  # NAVSIM's no-collision score when the ego hits only static objects
TTC_BOUND_S, TTC_STEP_S = 1.0, 0.1  # constant-velocity projection horizon and step, as NAVSIM's TTC
MIN_PROGRESS_M = 5.0  # NAVSIM: when the best safe progress is below this, every progress scores 1
# nuPlan's / NAVSIM's comfort bounds: (low, high) of each quantity, SI units
COMFORT_BOUNDS = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "lon_jerk": (-4.13, 4.13),
    "jerk": (0.0, 8.37),
    "yaw_rate": (-0.95, 0.95),
    "yaw_accel": (-1.93, 1.93),
}
WEIGHTS = {"ego_progress": 5.0, "time_to_collision_within_bound": 5.0, "comfort": 2.0}  # NAVSIM's, sum 12
COLUMNS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "score",
)  # NAVSIM's per-scene CSV, after token, valid


def half_extent(heading: np.ndarray, half_len: np.ndarray, half_wid: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Half the length of a box's projection on the unit axis at angle `axis`."""
    rel = axis - heading
    return half_len * np.abs(np.cos(rel)) + half_wid * np.abs(np.sin(rel))


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented boxes (..., 5) = (x, y, heading, half length, half width), broadcast:
    True where they share a point (boxes that just touch overlap)."""
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    apart = np.zeros(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]), dtype=bool)
    for axis in (a[..., 2], a[..., 2] + np.pi / 2, b[..., 2], b[..., 2] + np.pi / 2):  # each box's edge normals
        gap = np.abs(dx * np.cos(axis) + dy * np.sin(axis))
        reach = half_extent(a[..., 2], a[..., 3], a[..., 4], axis) + half_extent(b[..., 2], b[..., 3], b[..., 4], axis)
        apart |= gap > reach
    return ~apart


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, half_len: float, half_wid: float) -> np.ndarray:
    """The four corners (..., 4, 2) of boxes at (x, y) with `heading`."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    u = np.array([1.0, 1.0, -1.0, -1.0]) * half_len  # along the heading
    w = np.array([1.0, -1.0, -1.0, 1.0]) * half_wid
    return np.stack([x[..., None] + u * c - w * s, y[..., None] + u * s + w * c], axis=-1)


def kinematics(trajs: np.ndarray, previous: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Backward finite differences of poses (A, T, 2) at dt after the origin, the ego's pose dt before now
    `previous` (2,) giving its current velocity: velocity (A, T, 2), speed and heading (A, T), acceleration
    (A, T, 2), each at the plan's poses. The heading holds its last value while the ego stands still."""
    n = trajs.shape[0]
    pts = np.concatenate([np.broadcast_to(previous, (n, 1, 2)), np.zeros((n, 1, 2)), trajs], axis=1)
    vel = np.diff(pts, axis=1) / dt  # (A, T+1, 2): now, then at each pose
    speed = np.linalg.norm(vel, axis=-1)
    heading = np.arctan2(vel[..., 1], vel[..., 0])
    heading[:, 0] = np.where(speed[:, 0] > STOPPED_SPEED, heading[:, 0], 0.0)
    for t in range(1, heading.shape[1]):  # a standing ego keeps the heading it had
        heading[:, t] = np.where(speed[:, t] > STOPPED_SPEED, heading[:, t], heading[:, t - 1])
    heading = np.unwrap(heading, axis=1)
    acc = np.diff(vel, axis=1) / dt  # (A, T, 2)
    return {"velocity": vel, "speed": speed, "heading": heading, "accel": acc}


def comfort(trajs: np.ndarray, previous: np.ndarray, dt: float) -> np.ndarray:
    """(A,) True where every finite-difference quantity of COMFORT_BOUNDS stays in its bounds."""
    k = kinematics(trajs, previous, dt)
    h = k["heading"][:, 1:]
    fwd = np.stack([np.cos(h), np.sin(h)], axis=-1)  # (A, T, 2)
    lon = (k["accel"] * fwd).sum(-1)
    lat = fwd[..., 0] * k["accel"][..., 1] - fwd[..., 1] * k["accel"][..., 0]
    jerk = np.diff(k["accel"], axis=1) / dt
    yaw_rate = np.diff(k["heading"], axis=1) / dt
    values = {
        "lon_accel": lon,
        "lat_accel": lat,
        "lon_jerk": np.diff(lon, axis=1) / dt,
        "jerk": np.linalg.norm(jerk, axis=-1),
        "yaw_rate": yaw_rate,
        "yaw_accel": np.diff(yaw_rate, axis=1) / dt,
    }
    ok = np.ones(trajs.shape[0], dtype=bool)
    for name, (lo, hi) in COMFORT_BOUNDS.items():
        ok &= ((values[name] >= lo) & (values[name] <= hi)).all(axis=1)
    return ok


def agent_boxes(scene: Scene, time: np.ndarray) -> np.ndarray:
    """Boxes (*time.shape, N, 5) of the scene's agents at `time` seconds, each moving straight at its speed."""
    b = scene.boxes
    t = np.asarray(time)[..., None]
    x, y = b[:, 0] + b[:, 5] * t * np.cos(b[:, 2]), b[:, 1] + b[:, 5] * t * np.sin(b[:, 2])
    rest = np.broadcast_to(b[:, 2:5], (*t.shape[:-1], len(b), 3))
    return np.concatenate([x[..., None], y[..., None], rest], axis=-1)


def ego_boxes(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Ego boxes (..., 5) at poses (..., 2) with headings (...)."""
    half = np.broadcast_to(np.array(EGO_HALF), (*heading.shape, 2))
    return np.concatenate([xy, heading[..., None], half], axis=-1)


def at_fault(
    ego: np.ndarray, heading: np.ndarray, moving: np.ndarray, agents: np.ndarray, static: np.ndarray
) -> np.ndarray:
    """(..., N) overlaps of ego boxes (..., 5) with agent boxes (..., N, 5) that count against the ego: it moves,
    and the agent is static (N,) or its centre is ahead of the ego's (NAVSIM does not blame an ego hit from behind)."""
    e = ego[..., None, :]
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    ahead = (agents[..., 0] - e[..., 0]) * c + (agents[..., 1] - e[..., 1]) * s > 0.0
    return boxes_overlap(e, agents) & moving[..., None] & (ahead | static)


def no_at_fault_collisions(scene: Scene, trajs: np.ndarray, previous: np.ndarray, dt: float) -> np.ndarray:
    """(A,) 1 without an at-fault collision, STATIC_COLLISION when only static objects are hit, 0 otherwise."""
    if not len(scene.boxes):
        return np.ones(trajs.shape[0])
    k = kinematics(trajs, previous, dt)
    heading, moving = k["heading"][:, 1:], k["speed"][:, 1:] > STOPPED_SPEED  # (A, T)
    times = dt * np.arange(1, trajs.shape[1] + 1)
    static = scene.boxes[:, 6] == STATIC
    agents = agent_boxes(scene, times)[None]  # (1, T, N, 5)
    hit = at_fault(ego_boxes(trajs, heading), heading, moving, agents, static).any(axis=1)  # (A, N)
    return np.where(hit[:, ~static].any(axis=1), 0.0, np.where(hit[:, static].any(axis=1), STATIC_COLLISION, 1.0))


def time_to_collision_ok(scene: Scene, trajs: np.ndarray, previous: np.ndarray, dt: float) -> np.ndarray:
    """(A,) True unless, from some pose, the ego and the agents projected at constant velocity for up to
    TTC_BOUND_S collide at the ego's fault."""
    if not len(scene.boxes):
        return np.ones(trajs.shape[0], dtype=bool)
    k = kinematics(trajs, previous, dt)
    heading, speed = k["heading"][:, 1:], k["speed"][:, 1:]  # (A, T)
    moving = speed > STOPPED_SPEED
    taus = np.arange(1, round(TTC_BOUND_S / TTC_STEP_S) + 1) * TTC_STEP_S  # (S,)
    times = dt * np.arange(1, trajs.shape[1] + 1)
    fwd = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (A, T, 2)
    xy = trajs[:, :, None] + speed[..., None, None] * fwd[:, :, None] * taus[:, None]  # (A, T, S, 2)
    hd = np.broadcast_to(heading[..., None], xy.shape[:-1])
    agents = agent_boxes(scene, times[:, None] + taus[None])[None]  # (1, T, S, N, 5)
    mv = np.broadcast_to(moving[..., None], hd.shape)
    return ~at_fault(ego_boxes(xy, hd), hd, mv, agents, scene.boxes[:, 6] == STATIC).any(axis=(1, 2, 3))


def drivable_area_compliance(scene: Scene, trajs: np.ndarray, previous: np.ndarray, dt: float) -> np.ndarray:
    """(A,) True where every corner of the ego box at every pose lies on the road surface."""
    heading = kinematics(trajs, previous, dt)["heading"][:, 1:]
    corners = box_corners(trajs[..., 0], trajs[..., 1], heading, *EGO_HALF)  # (A, T, 4, 2)
    return on_road(scene, corners[..., 0], corners[..., 1]).all(axis=(1, 2))


def progress(trajs: np.ndarray) -> np.ndarray:
    """(A,) metres along the route: x of the last pose (the ego lane's arc length, within 0.1% at the world's
    curvatures), never negative."""
    return np.maximum(trajs[:, -1, 0], 0.0)


def candidate_metrics(scene: Scene, trajs: np.ndarray, previous: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Every sub-metric of candidate trajectories (A, T, 2) of one scene, ego progress in metres (A,)."""
    return {
        "no_at_fault_collisions": no_at_fault_collisions(scene, trajs, previous, dt),
        "drivable_area_compliance": drivable_area_compliance(scene, trajs, previous, dt).astype(float),
        "progress_m": progress(trajs),
        "time_to_collision_within_bound": time_to_collision_ok(scene, trajs, previous, dt).astype(float),
        "comfort": comfort(trajs, previous, dt).astype(float),
    }


def best_safe_progress(table: dict[str, np.ndarray]) -> float:
    """The most progress among candidates without any collision that stay on the road (0 if none)."""
    safe = (table["no_at_fault_collisions"] == 1.0) & (table["drivable_area_compliance"] == 1.0)
    return float(table["progress_m"][safe].max()) if safe.any() else 0.0


def pdm_scores(table: dict[str, np.ndarray], best: float) -> dict[str, np.ndarray]:
    """NAVSIM's per-scene columns of candidates from their `candidate_metrics` and the scene's best safe progress:
    score = NC * DAC * (5 EP + 5 TTC + 2 comfort) / 12, EP = progress / best clipped to [0, 1]."""
    ep = np.clip(table["progress_m"] / best, 0.0, 1.0) if best >= MIN_PROGRESS_M else np.ones_like(table["progress_m"])
    out = {k: table[k] for k in COLUMNS if k in table} | {"ego_progress": ep}
    weighted = sum(w * out[k] for k, w in WEIGHTS.items()) / sum(WEIGHTS.values())
    out["score"] = out["no_at_fault_collisions"] * out["drivable_area_compliance"] * weighted
    return {k: out[k] for k in COLUMNS} | {"progress_m": table["progress_m"]}


def previous_pose(history: np.ndarray) -> np.ndarray:
    """The ego's (x, y) one history step (dt) before now, from a history (L, 5) that ends at the origin."""
    return history[-2, :2].astype(np.float64)
