"""Ego kinematics: a history driven with a given style, the expert's plan (lane following, braking
for what blocks the lane) and the host's own, partly obstacle-blind reference plan."""

from __future__ import annotations

import numpy as np

from model.style import STYLE_ACCEL_SCALE
from model.world.scene import EGO_HALF, Scene, lane_offset

MIN_SPEED = 0.5  # m/s, the history never stops
SIM_DT = 0.1  # s, expert integration step
STOP_GAP = 3.0  # m kept to a blocker's rear
BRAKE = 4.0  # m/s^2 comfortable deceleration
P_BLIND = 0.6  # the host's reference ignores obstacles in this share of scenes


def _unit_rms(rng: np.random.Generator, n: int) -> np.ndarray:
    """n samples of a random zero-mean-ish signal scaled to rms 1."""
    z = rng.standard_normal(n)
    return z / np.sqrt(np.mean(z * z))


def ego_history(
    rng: np.random.Generator, style: np.ndarray, speed: float, length: int, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """History (L, 5) of (x, y, psi, v, a), oldest first, ending at the origin with heading 0, whose kinematic
    style score is `style`; and the ego state (3,) = (speed, yaw rate, accel). The speed may be raised so v >= 0.5."""
    a = STYLE_ACCEL_SCALE * style[0] * _unit_rms(rng, length)  # rms(a) = 2 s_lon
    lat = STYLE_ACCEL_SCALE * style[1] * _unit_rms(rng, length - 1)  # rms(v dpsi/dt) = 2 s_lat
    v = np.empty(length)
    v[-1] = speed
    for i in range(length - 2, -1, -1):  # trapezoidal integration backwards from now
        v[i] = v[i + 1] - 0.5 * (a[i] + a[i + 1]) * dt
    v += max(0.0, MIN_SPEED - v.min())
    v_mid = 0.5 * (v[1:] + v[:-1])
    dpsi = lat * dt / v_mid
    psi = np.concatenate([[0.0], np.cumsum(dpsi)])
    psi_mid = 0.5 * (psi[1:] + psi[:-1])
    xy = np.concatenate(
        [np.zeros((1, 2)), np.cumsum(np.stack([v_mid * np.cos(psi_mid), v_mid * np.sin(psi_mid)], -1) * dt, 0)]
    )
    rot = -psi[-1]  # into the frame of the last pose
    rel = xy - xy[-1]
    x = rel[:, 0] * np.cos(rot) - rel[:, 1] * np.sin(rot)
    y = rel[:, 0] * np.sin(rot) + rel[:, 1] * np.cos(rot)
    history = np.stack([x, y, psi - psi[-1], v, a], axis=-1)
    ego = np.array([v[-1], dpsi[-1] / dt, a[-1]])
    return history, ego


def stop_limit(scene: Scene, t: float, x_ego: float) -> float:
    """Furthest x the ego front may reach at time t: STOP_GAP before the nearest box in the ego lane ahead."""
    if not len(scene.boxes):
        return np.inf
    b = scene.boxes
    bx = b[:, 0] + b[:, 5] * t * np.cos(b[:, 2])
    by = b[:, 1] + b[:, 5] * t * np.sin(b[:, 2])
    reach = np.abs(np.sin(b[:, 2] - np.arctan(scene.curvature * bx))) * b[:, 3] + b[:, 4]  # lateral half extent
    in_lane = np.abs(lane_offset(scene, bx, by)) - reach < EGO_HALF[1] + 0.5  # overlaps the ego's corridor
    rear = bx - b[:, 3]
    ahead = in_lane & (rear > x_ego)
    return float(rear[ahead].min() - STOP_GAP) if ahead.any() else np.inf


def lane_follow(scene: Scene, horizon: int, dt: float, brake_for_blockers: bool) -> np.ndarray:
    """Poses (T, 2) at 0.5 s steps along the ego lane's centreline; speed seeks a style-dependent target and
    (if asked) brakes to stop STOP_GAP before what blocks the lane."""
    s_lon = float(scene.style[0])
    v, x = scene.speed, 0.0
    v_target, accel = scene.speed + 2.0 * s_lon, 0.5 + 1.5 * s_lon
    steps = int(round(dt / SIM_DT))
    out = []
    for i in range(horizon * steps):
        t = (i + 1) * SIM_DT
        limit = stop_limit(scene, t, x + EGO_HALF[0]) - EGO_HALF[0] if brake_for_blockers else np.inf
        gap = limit - x
        if gap < v * v / (2 * BRAKE) + 0.5:
            v = max(0.0, v - BRAKE * SIM_DT * (1.0 if gap > 0 else 2.0))
        else:
            v = min(v_target, v + accel * SIM_DT)
        x = min(x + v * SIM_DT, max(limit, x)) if brake_for_blockers else x + v * SIM_DT
        if (i + 1) % steps == 0:
            out.append([x, 0.5 * scene.curvature * x * x])
    return np.asarray(out)


def expert_trajectory(scene: Scene, horizon: int, dt: float) -> np.ndarray:
    """The expert's plan (T, 2): lane following that brakes for blockers."""
    return lane_follow(scene, horizon, dt, brake_for_blockers=True)


def host_reference(rng: np.random.Generator, scene: Scene, expert: np.ndarray, dt: float) -> np.ndarray:
    """The host's own plan (T, 2): in P_BLIND of scenes it ignores obstacles; always a little off in speed and
    lateral."""
    plan = (
        lane_follow(scene, expert.shape[0], dt, brake_for_blockers=False) if rng.random() < P_BLIND else expert.copy()
    )
    plan[:, 0] *= rng.uniform(0.9, 1.1)
    plan[:, 1] += rng.normal(0.0, 0.3) * np.arange(1, len(plan) + 1) / len(plan)
    return plan
