"""Rasters of a scene on a grid over the preset's extent: the 8-class semantic map, the host's predicted
future occupancy, and the ground-truth 4-channel cost map (dynamic, offroad, static, drivability)."""

from __future__ import annotations

import numpy as np

from model.config import PlanSConfig
from model.world.scene import EGO_HALF, PEDESTRIAN, STATIC, VEHICLE, Scene, box_distance, lane_offset, on_road

BACKGROUND, ROAD, WALKWAY, CENTERLINE, STATIC_OBJECT, VEHICLE_ID, PEDESTRIAN_ID, EGO_ID = range(8)
SWEEP_S = 1.5  # s: the dynamic channel covers each agent's footprint over this horizon
OCCUPANCY_TIMES = (0.5, 1.0, 1.5)  # s: future occupancy the host's world model predicts
STATIC_MARGIN = 0.5  # m around stationary obstacles
CENTERLINE_HALF = 0.3  # m: half width of the painted route centreline (at least half a cell)
MARGIN_BASE, MARGIN_PER_SPEED = 0.8, 0.15  # m, m per m/s
MARGIN_STYLE_GAIN = 1.2  # conservative x1.6, neutral x1.0, aggressive x0.4
NEUTRAL_STYLE = (0.5, 0.5)  # the style_free target's margin: x1.0 whatever the scene's style
NOISY_VELOCITY_SD = 1.0  # m/s per axis: host_future=noisy misjudges each agent's velocity, so its error grows with t
NOISY_MISS = 0.15  # share of moving agents host_future=noisy does not predict at all


def cell_points(cfg: PlanSConfig, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Metric centres (h, w) of an h x w grid over the preset's extent: x down the rows, y across the columns."""
    xs = cfg.x_min + (np.arange(h) + 0.5) * (cfg.x_max - cfg.x_min) / h
    ys = cfg.y_min + (np.arange(w) + 0.5) * (cfg.y_max - cfg.y_min) / w
    return np.meshgrid(xs, ys, indexing="ij")


def safety_margin(speed: float, style: np.ndarray) -> float:
    """Dilation of agents' swept footprints: grows with ego speed, shrinks with aggressiveness mean(style)."""
    return (MARGIN_BASE + MARGIN_PER_SPEED * speed) * (
        1.0 + 0.5 * MARGIN_STYLE_GAIN - MARGIN_STYLE_GAIN * float(np.mean(style))
    )


def _inside(scene: Scene, kinds: tuple[int, ...], x: np.ndarray, y: np.ndarray, t: float = 0.0) -> np.ndarray:
    """True where a box of one of `kinds` covers the point at time t."""
    boxes = scene.boxes[np.isin(scene.boxes[:, 6], kinds)]
    if not len(boxes):
        return np.zeros(x.shape, dtype=bool)
    return (box_distance(boxes, x, y, t, t) <= 0.0).any(axis=0)


def semantic_raster(scene: Scene, cfg: PlanSConfig, h: int, w: int) -> np.ndarray:
    """Class ids (h, w) uint8: 0 background, 1 road, 2 walkway, 3 route centreline, 4 static, 5 vehicle,
    6 pedestrian, 7 ego."""
    x, y = cell_points(cfg, h, w)
    d = lane_offset(scene, x, y)
    sem = np.zeros((h, w), dtype=np.uint8)
    walk = (d > scene.road_left) & (d < scene.road_left + scene.walk_width) | (d < scene.road_right) & (
        d > scene.road_right - scene.walk_width
    )
    sem[walk] = WALKWAY
    sem[on_road(scene, x, y)] = ROAD
    half = max(CENTERLINE_HALF, 0.5 * (cfg.y_max - cfg.y_min) / w)
    sem[np.abs(d) < half] = CENTERLINE
    if len(scene.boxes):
        inside = box_distance(scene.boxes, x, y) <= 0.0  # (N, h, w)
        for kind, cls in ((STATIC, STATIC_OBJECT), (VEHICLE, VEHICLE_ID), (PEDESTRIAN, PEDESTRIAN_ID)):
            sem[inside[scene.boxes[:, 6] == kind].any(axis=0)] = cls
    sem[(np.abs(x) <= EGO_HALF[0]) & (np.abs(y) <= EGO_HALF[1])] = EGO_ID
    return sem


def future_occupancy(
    scene: Scene, cfg: PlanSConfig, h: int, w: int, mode: str = "oracle", rng: np.random.Generator | None = None
) -> np.ndarray:
    """(len(OCCUPANCY_TIMES), h, w) float32: where moving agents will be, as the host's world model predicts it.
    `mode` (the config's host_future): "oracle" the true future; "lagged" the present boxes in every slot (a model
    that does not extrapolate); "noisy" each agent displaced by t times a velocity error drawn from `rng`, and some
    agents missed."""
    x, y = cell_points(cfg, h, w)
    if mode == "oracle":
        slots = [_inside(scene, (VEHICLE, PEDESTRIAN), x, y, t) for t in OCCUPANCY_TIMES]
    elif mode == "lagged":
        slots = [_inside(scene, (VEHICLE, PEDESTRIAN), x, y, 0.0)] * len(OCCUPANCY_TIMES)
    elif mode == "noisy":
        slots = _noisy_slots(scene, x, y, rng if rng is not None else np.random.default_rng(0))
    else:
        raise ValueError(f"host_future={mode!r}: expected one of oracle, noisy, lagged")
    return np.stack(slots).astype(np.float32)


def _noisy_slots(scene: Scene, x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """The noisy host's occupancy slots: a fixed wrong velocity per agent (error t * dv), NOISY_MISS of them unseen."""
    boxes = scene.boxes[np.isin(scene.boxes[:, 6], (VEHICLE, PEDESTRIAN))]
    dv = rng.normal(0.0, NOISY_VELOCITY_SD, (len(boxes), 2))  # drawn before the misses: the draws' order is fixed
    seen = rng.random(len(boxes)) >= NOISY_MISS
    boxes, dv = boxes[seen], dv[seen]
    slots = []
    for t in OCCUPANCY_TIMES:
        if not len(boxes):
            slots.append(np.zeros(x.shape, dtype=bool))
            continue
        moved = boxes.copy()
        moved[:, :2] += t * dv
        slots.append((box_distance(moved, x, y, t, t) <= 0.0).any(axis=0))
    return slots


def agent_distance(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance (h, w) to the nearest moving agent's footprint swept over SWEEP_S (inf without agents)."""
    boxes = scene.boxes[np.isin(scene.boxes[:, 6], (VEHICLE, PEDESTRIAN))]
    if not len(boxes):
        return np.full(x.shape, np.inf)
    return box_distance(boxes, x, y, 0.0, SWEEP_S).min(axis=0)


def cost_gt(scene: Scene, cfg: PlanSConfig, style: np.ndarray | None = None) -> np.ndarray:
    """The BCE target (4, H, W) float32 at the config's grid. cost_target "styled": the masks of cost_masks for the
    scene's style (or `style`), in {0, 1}; "style_free" (the paper's): the masks with the neutral margin whatever
    the style, Gaussian-smoothed by target_sigma_m metres, in [0, 1]."""
    masks = cost_masks(scene, cfg, style)
    if cfg.cost_target == "style_free":
        return smooth_metric(masks, cfg.target_sigma_m, cfg.cell_x, cfg.cell_y)
    return masks


def smooth_metric(masks: np.ndarray, sigma_m: float, cell_x: float, cell_y: float) -> np.ndarray:
    """Separable Gaussian smoothing of (K, H, W) with sigma_m metres on both axes (rows are x, columns y), radius
    ceil(3 sigma) cells, the kernel normalised, edges replicated (a border cell keeps its value in flat regions)."""
    out = masks.astype(np.float64)
    for axis, cell in ((1, cell_x), (2, cell_y)):
        sigma = sigma_m / cell
        radius = max(1, int(np.ceil(3.0 * sigma)))
        taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
        taps /= taps.sum()
        pad = [(0, 0)] * 3
        pad[axis] = (radius, radius)
        padded, n = np.pad(out, pad, mode="edge"), out.shape[axis]
        out = sum(wt * np.take(padded, np.arange(k, k + n), axis=axis) for k, wt in enumerate(taps))
    return out.astype(np.float32)


def cost_masks(scene: Scene, cfg: PlanSConfig, style: np.ndarray | None = None) -> np.ndarray:
    """Binary masks (4, H, W) float32 in {0, 1}: the dynamic channel's margin is that of the scene's style (or
    `style`), or the neutral one under cost_target "style_free"; what AUROC and IoU are measured against."""
    x, y = cell_points(cfg, cfg.grid_h, cfg.grid_w)
    if cfg.cost_target == "style_free":
        style = np.asarray(NEUTRAL_STYLE)
    margin = safety_margin(scene.speed, scene.style if style is None else style)
    dynamic = agent_distance(scene, x, y) <= margin
    statics = scene.boxes[scene.boxes[:, 6] == STATIC]
    static = (
        (box_distance(statics, x, y) <= STATIC_MARGIN).any(axis=0) if len(statics) else np.zeros(x.shape, dtype=bool)
    )
    offroad = ~on_road(scene, x, y)
    drivable = np.abs(lane_offset(scene, x, y)) <= 0.5 * scene.lane_width - 0.5
    return np.stack([dynamic, offroad, static, drivable]).astype(np.float32)
