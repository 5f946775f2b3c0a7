"""Ego kinematics: a history driven with a given style, the expert's plan and the host's own, partly
obstacle-blind reference plan.

The expert plans laterally as well as in speed: it keeps its lane while that costs no progress; when something
blocks the lane it nudges within the lane or changes to a neighbouring lane if that manoeuvre keeps a
style-dependent clearance and time gap to every box over the horizon (a conservative driver needs larger gaps), and
brakes behind the blocker only when no manoeuvre is both safe and worth it. A lateral offset `d` is measured as
`lane_offset` is (a shift of the ego lane's curve), so a curved road keeps its lanes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.style import STYLE_ACCEL_SCALE
from model.world.scene import EGO_HALF, Scene, in_ego_corridor

MIN_SPEED = 0.5  # m/s, the history never stops
SIM_DT = 0.1  # s, expert integration step
STOP_GAP = 3.0  # m kept to a blocker's rear
BRAKE = 4.0  # m/s^2: the hardest the expert brakes (nuPlan's comfort bound is 4.05)
BRAKE_ONSET = 1.0  # m/s^2: the expert starts braking once stopping in the gap left needs this much
BRAKE_MARGIN = 1.3  # it brakes this much harder than the gap needs, so a jerk-limited ramp still stops in time
JERK = 3.0  # m/s^3: the expert's acceleration changes no faster (nuPlan's bound is 4.13)
SPEED_GAIN = 1.0  # 1/s: how fast it closes a small gap to its target speed
REACH_SPEED = 1.0  # m/s: the slowest speed the expert assumes when it asks when it will reach a box
NUDGE_SHARES = (0.25, 0.5)  # nudge offsets, as shares of the lane width: up to straddling the lane line
ROAD_ROOM = 0.1  # m a manoeuvre keeps between the ego's side and the road's edge
LANE_CHANGE_S = (3.5, 2.5)  # s to complete a lane change: (conservative, aggressive); quintic lateral profile
NUDGE_S = (2.0, 1.5)  # s to complete a nudge
CLEARANCE_M = (0.8, 0.3)  # lateral clearance the expert keeps to every box while manoeuvring
GAP_S = (1.5, 0.6)  # time gap (s at the ego's speed) it keeps ahead of its front while manoeuvring
KEEP_SLACK_M = 1.0  # keeping the lane loses less progress than this: no manoeuvre
NUDGE_COST_M, LANE_CHANGE_COST_M = 1.0, 3.0  # progress a manoeuvre must gain over braking in the lane
REGIMES = {"stress": 0.6, "navsim": 0.12}  # share of scenes where the host's own plan is blind to obstacles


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


@dataclass(frozen=True)
class Manoeuvre:
    """A lateral plan: move to offset `target` (m from the ego lane's centreline) in `duration` seconds."""

    kind: str  # "keep", "nudge" or "lane change"
    target: float = 0.0
    duration: float = 1.0

    def offset(self, t: np.ndarray) -> np.ndarray:
        """Lateral offsets at times t: a quintic from 0 to target (zero lateral speed and acceleration at both
        ends)."""
        u = np.clip(t / self.duration, 0.0, 1.0)
        return self.target * u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


def _styled(pair: tuple[float, float], aggressiveness: float) -> float:
    """A style-dependent quantity: its conservative value at aggressiveness 0, its aggressive one at 1."""
    return pair[0] + (pair[1] - pair[0]) * aggressiveness


def stop_limit(scene: Scene, t: float, front: float, speed: float, plan: Manoeuvre) -> float:
    """Furthest x the ego front may reach: STOP_GAP before the nearest box ahead (its rear at time t) that will
    overlap the ego's corridor when the ego reaches it at its present speed, on the plan's lateral offset then.
    So the expert brakes for what moves into its path (a crossing pedestrian, an agent drifting off a curve) and
    not for what its own manoeuvre takes it away from in time."""
    b = scene.boxes
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    rear = b[:, 0] + b[:, 5] * t * c - b[:, 3]
    ahead = rear > front
    when = t + np.clip((rear - front) / max(speed, REACH_SPEED), 0.0, None)  # (boxes,) when the ego gets there
    bx, by = b[:, 0] + b[:, 5] * when * c, b[:, 1] + b[:, 5] * when * s
    hit = ahead & in_ego_corridor(scene.curvature, b, bx, by, plan.offset(when))
    return float(rear[hit].min() - STOP_GAP) if hit.any() else np.inf


def drive(
    scene: Scene, horizon: int, dt: float, plan: Manoeuvre, brake_for_blockers: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate one lateral plan with speed seeking a style-dependent target and (if asked) braking, jerk-limited,
    to stop STOP_GAP before what blocks its path (stop_limit). Returns the poses (T, 2) at dt steps and the
    fine states (N, 3) of (t, x, d) at SIM_DT steps."""
    s_lon = float(scene.style[0])
    v, x, a = scene.speed, 0.0, 0.0
    v_target, accel = scene.speed + 2.0 * s_lon, 0.5 + 1.5 * s_lon
    steps = int(round(dt / SIM_DT))
    times = SIM_DT * np.arange(1, horizon * steps + 1)
    d = plan.offset(times)
    brake = brake_for_blockers and len(scene.boxes) > 0
    xs = np.empty(len(times))
    for i, t in enumerate(times):
        limit = stop_limit(scene, t, x + EGO_HALF[0], v, plan) - EGO_HALF[0] if brake else np.inf
        need = v * v / (2.0 * max(limit - x, 0.1))  # deceleration that stops the ego at the limit
        if need > BRAKE_ONSET:
            wanted = -min(BRAKE_MARGIN * need, BRAKE)
        else:
            wanted = min(accel, SPEED_GAIN * (v_target - v))
        a += float(np.clip(wanted - a, -JERK * SIM_DT, JERK * SIM_DT))  # jerk-limited
        v = max(0.0, v + a * SIM_DT)
        a = a if v > 0.0 else 0.0
        x = min(x + v * SIM_DT, max(limit, x))
        xs[i] = x
    states = np.stack([times, xs, d], axis=-1)
    pick = states[steps - 1 :: steps]
    return np.stack([pick[:, 1], 0.5 * scene.curvature * pick[:, 1] ** 2 + pick[:, 2]], axis=-1), states


def lane_follow(scene: Scene, horizon: int, dt: float, brake_for_blockers: bool) -> np.ndarray:
    """Poses (T, 2) at dt steps along the ego lane's centreline (see `drive`)."""
    return drive(scene, horizon, dt, Manoeuvre("keep"), brake_for_blockers)[0]


def keeps_clear(scene: Scene, states: np.ndarray, target: float, aggressiveness: float) -> bool:
    """True if the ego, at every fine state (t, x, d), keeps the style's clearance to every box at t, and its time
    gap in the lane it moves to. The ego is covered by discs of its half width along its length, plus one disc as
    far ahead of its front, at the target offset, as the time gap at its current speed (gap acceptance)."""
    if not len(scene.boxes):
        return True
    clearance, gap_s = _styled(CLEARANCE_M, aggressiveness), _styled(GAP_S, aggressiveness)
    t, x, d = states[:, 0], states[:, 1], states[:, 2]
    speed = np.gradient(x, SIM_DT) if len(x) > 1 else np.zeros_like(x)
    reach = EGO_HALF[0] - EGO_HALF[1]
    b = scene.boxes
    bx = b[:, 0] + b[:, 5] * t[:, None] * np.cos(b[:, 2])  # (N, boxes): each box at each state's time
    by = b[:, 1] + b[:, 5] * t[:, None] * np.sin(b[:, 2])
    for along in (-reach, 0.0, reach, None):  # None: the time-gap disc ahead of the front, in the target lane
        xs = x + (reach + gap_s * speed if along is None else along)
        ys = 0.5 * scene.curvature * xs * xs + (target if along is None else d)
        dx, dy = xs[:, None] - bx, ys[:, None] - by
        u = np.abs(dx * np.cos(b[:, 2]) + dy * np.sin(b[:, 2])) - b[:, 3]
        w = np.abs(-dx * np.sin(b[:, 2]) + dy * np.cos(b[:, 2])) - b[:, 4]
        if (np.hypot(np.maximum(u, 0.0), np.maximum(w, 0.0)) < EGO_HALF[1] + clearance).any():
            return False
    return True


def manoeuvres(scene: Scene, aggressiveness: float) -> list[Manoeuvre]:
    """Nudges to either side (towards, at most onto, the lane line) and changes to each neighbouring lane, those
    that keep the ego on the road."""
    nudge_s, change_s = _styled(NUDGE_S, aggressiveness), _styled(LANE_CHANGE_S, aggressiveness)
    out = [
        Manoeuvre("nudge", side * share * scene.lane_width, nudge_s) for share in NUDGE_SHARES for side in (1.0, -1.0)
    ]
    out += [
        Manoeuvre("lane change", float(offset), change_s)
        for offset in scene.lane_offsets
        if np.isclose(abs(offset), scene.lane_width)
    ]
    room = EGO_HALF[1] + ROAD_ROOM
    return [m for m in out if scene.road_right + room <= m.target <= scene.road_left - room]


def expert_trajectory(scene: Scene, horizon: int, dt: float) -> np.ndarray:
    """The expert's plan (T, 2): its lane while keeping it costs no progress; else the safe manoeuvre that gains
    most progress over braking in the lane (net of its cost), if any gains at all; else braking in the lane."""
    keep = lane_follow(scene, horizon, dt, brake_for_blockers=True)
    free = lane_follow(scene, horizon, dt, brake_for_blockers=False)
    if keep[-1, 0] >= free[-1, 0] - KEEP_SLACK_M:
        return keep
    aggressiveness = float(np.mean(scene.style))
    best, best_value = keep, keep[-1, 0]
    for plan in manoeuvres(scene, aggressiveness):
        poses, states = drive(scene, horizon, dt, plan, brake_for_blockers=True)
        cost = LANE_CHANGE_COST_M if plan.kind == "lane change" else NUDGE_COST_M
        value = poses[-1, 0] - cost
        if value > best_value and keeps_clear(scene, states, plan.target, aggressiveness):
            best, best_value = poses, value
    return best


def host_reference(
    rng: np.random.Generator, scene: Scene, expert: np.ndarray, dt: float, blind: float = REGIMES["stress"]
) -> np.ndarray:
    """The host's own plan (T, 2): in a share `blind` of scenes it follows its lane ignoring obstacles, else the
    expert's plan; always a little off in speed and lateral. The one draw that decides blindness is the same for
    every `blind`, so the regimes see the same scenes and the same hosts' errors."""
    blinded = rng.random() < blind
    plan = lane_follow(scene, expert.shape[0], dt, brake_for_blockers=False) if blinded else expert.copy()
    plan[:, 0] *= rng.uniform(0.9, 1.1)
    plan[:, 1] += rng.normal(0.0, 0.3) * np.arange(1, len(plan) + 1) / len(plan)
    return plan
