"""Behaviour-based ego segments for the query database: a library of plausible manoeuvres.

Each segment of the ego car is one manoeuvre from ``MANOEUVRES``, chosen at random among the
ones that make sense from the segment's start (e.g. ``follow`` needs the environment car E
ahead in the ego's lane, ``merge_behind`` needs E in a neighbouring lane), with random
parameters. A manoeuvre is a smooth reference: a lateral path x_ref(t) made of up to two
cosine-smoothstep transitions (x0 → x1 over [a1, a1 + d1], then x1 → x2 over [a2, a2 + d2])
and a speed reference that eases from the start speed to v1 over [b, b + e].

A closed-loop tracker turns the reference into the usual ``INTERVALS`` piecewise-constant
controls (the stored representation, re-simulated exactly), interval by interval:

- acceleration: the constant u_a that lands the speed exactly on its goal at the interval's
  end (v_end = c + (v − c)·0.9^10), the goal being the speed reference capped by a following
  distance to E when E is in the ego's path ahead (``follow`` sets its own headway);
- steering: the best of ``STEER_GRID`` candidate values (refined by a parabola), each
  simulated over the interval, scored on the lateral error along the interval and one second
  of preview, with penalties for heading beyond ``MAX_HEADING`` from the road direction and for
  leaving the asphalt (the shoulder for ``drift_shoulder``);
- a lane change into E's lane waits (its transition start moves on by a second) while E is
  alongside or would be within ``MERGE_CLEARANCE`` over the next two seconds;
- E's state at each interval start is exact: E is causal, so simulating it on the ego's
  prefix gives the same states as the full segment.

Segments that still leave the asphalt, turn too far or come too close to E are redrawn by the
builder (``app.driving.querydb``). Controls are rounded to float32 precision, so the stored
float32 values re-create every trajectory exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    CAR_LENGTH,
    CAR_WIDTH,
    DT,
    INTERVALS,
    LANE_WIDTH,
    ROAD_HALF_WIDTH,
    STEPS_PER_INTERVAL,
    nearest_lane,
    rollout,
)
from app.driving.scenarios import env_segment

MANOEUVRES = (
    "keep_lane",
    "speed_up",
    "brake",
    "change_lane_left",
    "change_lane_right",
    "follow",
    "overtake",
    "merge_behind",
    "merge_in_front",
    "hesitate",
    "nudge",
    "drift_shoulder",
)
"""Manoeuvre labels; a segment's label is its index in this tuple. Left is −x."""
WEIGHTS = {
    "keep_lane": 1.0,
    "speed_up": 0.8,
    "brake": 0.8,
    "change_lane_left": 1.0,
    "change_lane_right": 1.0,
    "follow": 1.5,
    "overtake": 1.5,
    "merge_behind": 1.2,
    "merge_in_front": 1.2,
    "hesitate": 0.6,
    "nudge": 0.6,
}
"""Relative probability of each manoeuvre among the feasible ones (drift: ``DRIFT_FRACTION``)."""
DRIFT_FRACTION = 0.01
"""Probability that a segment starting in an outer lane is a labelled drift onto the shoulder."""
MAX_HEADING = 0.35
"""Heading deviation from the road direction (rad, 20°) the tracker avoids."""
MERGE_CLEARANCE = 0.27
"""Centre distance along the road that a lane change into E's lane keeps from E."""
STEER_GRID = np.linspace(-1.0, 1.0, 41)
PREVIEW = 1.0
"""Seconds of lateral preview in the steering score."""
MIN_SPEED = 0.1
INTERVAL_S = STEPS_PER_INTERVAL * DT
_DECAY = (1.0 - DT) ** STEPS_PER_INTERVAL  # speed memory over one interval


def quantise(controls: np.ndarray) -> np.ndarray:
    """Controls rounded to float32 precision and returned as float64 (shape unchanged)."""
    return np.asarray(controls, dtype=np.float32).astype(np.float64)


@dataclass
class Plan:
    """References of m manoeuvres, (m,) arrays; times in seconds from the segment start."""

    manoeuvre: np.ndarray  # int index into MANOEUVRES
    x0: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    a1: np.ndarray
    d1: np.ndarray
    a2: np.ndarray
    d2: np.ndarray
    v0: np.ndarray
    v1: np.ndarray
    b: np.ndarray
    e: np.ndarray
    headway: np.ndarray  # s, time headway kept behind E ahead
    min_gap: np.ndarray  # bumper gap kept behind E ahead at standstill
    gated: np.ndarray  # bool: the x0 → x1 transition waits for a clear lane
    drift: np.ndarray  # bool: allowed on the shoulder

    def x_ref(self, t: np.ndarray) -> np.ndarray:
        """Reference lateral position at times t (m, ...) or broadcastable."""
        shape = (-1,) + (1,) * (np.ndim(t) - 1)
        r = [np.reshape(a, shape) for a in (self.x0, self.x1, self.x2)]
        a1, d1, a2, d2 = (np.reshape(a, shape) for a in (self.a1, self.d1, self.a2, self.d2))
        return r[0] + (r[1] - r[0]) * _ease((t - a1) / d1) + (r[2] - r[1]) * _ease((t - a2) / d2)

    def v_ref(self, t: np.ndarray) -> np.ndarray:
        """Reference speed at times t, (m,)."""
        return self.v0 + (self.v1 - self.v0) * _ease((t - self.b) / self.e)


def _ease(u: np.ndarray) -> np.ndarray:
    """Cosine smoothstep: 0 for u ≤ 0, 1 for u ≥ 1, C¹ in between."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(u, 0.0, 1.0))


def _situation(ego0: np.ndarray, env0: np.ndarray) -> dict[str, np.ndarray]:
    """Where E is relative to the ego at the segment start (all (m,) arrays)."""
    lane = nearest_lane(ego0[:, 0])
    env_lane = nearest_lane(env0[:, 0])
    dy = env0[:, 1] - ego0[:, 1]
    same = np.abs(env0[:, 0] - ego0[:, 0]) < 0.1
    adjacent = (np.abs(env_lane - lane) == 1) & (np.abs(env0[:, 0] - env_lane * LANE_WIDTH) < 0.08)
    return {
        "lane": lane,
        "env_lane": env_lane,
        "dy": dy,
        "ahead_same": same & (dy > 0.2) & (dy < 1.4),
        "adjacent_near": adjacent & (dy > -0.7) & (dy < 0.7),
        "v": ego0[:, 3],
    }


def feasible(ego0: np.ndarray, env0: np.ndarray) -> np.ndarray:
    """(m, len(MANOEUVRES)) bool: which manoeuvres make sense from each start."""
    sit = _situation(ego0, env0)
    lane = sit["lane"]
    ok = np.ones((len(ego0), len(MANOEUVRES)), dtype=bool)
    col = {name: i for i, name in enumerate(MANOEUVRES)}
    ok[:, col["speed_up"]] = sit["v"] < 0.8
    ok[:, col["brake"]] = sit["v"] > 0.35
    ok[:, col["change_lane_left"]] = lane > -1
    ok[:, col["change_lane_right"]] = lane < 1
    ok[:, col["follow"]] = sit["ahead_same"]
    ok[:, col["overtake"]] = sit["ahead_same"]
    ok[:, col["merge_behind"]] = sit["adjacent_near"]
    ok[:, col["merge_in_front"]] = sit["adjacent_near"]
    ok[:, col["drift_shoulder"]] = lane != 0
    return ok


def choose_manoeuvres(
    ego0: np.ndarray,
    env0: np.ndarray,
    rng: np.random.Generator,
    drift_fraction: float,
    avoid: np.ndarray | None = None,
) -> np.ndarray:
    """Draw one feasible manoeuvre index per start (m,) by ``WEIGHTS``; drifts by
    ``drift_fraction`` where they are feasible. ``avoid`` (m,) names a manoeuvre per row
    (−1: none) not to draw unless it is the only feasible one (the other option's)."""
    ok = feasible(ego0, env0)
    weights = np.array([WEIGHTS.get(name, 0.0) for name in MANOEUVRES]) * ok
    if avoid is not None:
        rows = np.flatnonzero(np.asarray(avoid) >= 0)
        cut = weights.copy()
        cut[rows, np.asarray(avoid)[rows]] = 0.0
        weights = np.where(cut.sum(axis=1, keepdims=True) > 0, cut, weights)
    cdf = np.cumsum(weights, axis=1)
    pick = (rng.uniform(size=len(ego0))[:, None] * cdf[:, -1:] >= cdf).sum(axis=1)
    drift = ok[:, MANOEUVRES.index("drift_shoulder")] & (
        rng.uniform(size=len(ego0)) < drift_fraction
    )
    return np.where(drift, MANOEUVRES.index("drift_shoulder"), pick).astype(np.int64)


def make_plan(
    manoeuvre: np.ndarray, ego0: np.ndarray, env0: np.ndarray, rng: np.random.Generator
) -> Plan:
    """Random parameters of the given manoeuvres from their start states (see the docstring)."""
    m = len(manoeuvre)
    sit = _situation(ego0, env0)
    u = rng.uniform(size=(8, m))
    lane_x = sit["lane"] * LANE_WIDTH
    v = ego0[:, 3]
    x = ego0[:, 0]

    def span(i, lo, hi):
        return lo + (hi - lo) * u[i]

    p = Plan(
        manoeuvre=np.asarray(manoeuvre, dtype=np.int64),
        x0=x.copy(),
        x1=lane_x + span(0, -0.012, 0.012),
        x2=np.zeros(m),
        a1=span(1, 0.0, 0.8),
        d1=span(2, 1.5, 3.0),
        a2=np.full(m, 10.0),
        d2=np.ones(m),
        v0=v.copy(),
        v1=np.clip(v + 0.25 * (u[3] - 0.5), 0.3, 1.0),
        b=span(4, 0.0, 1.5),
        e=span(5, 1.5, 3.0),
        headway=np.full(m, 0.7),
        min_gap=np.full(m, 0.06),
        gated=np.zeros(m, dtype=bool),
        drift=np.zeros(m, dtype=bool),
    )
    names = np.array(MANOEUVRES)[manoeuvre]
    env_side = np.sign(sit["env_lane"] - sit["lane"])
    free_side = np.where(sit["lane"] == 1, -1, np.where(sit["lane"] == -1, 1, 0))
    free_side = np.where(free_side == 0, np.where(u[6] < 0.5, -1, 1), free_side)
    toward = np.where(u[6] < 0.5, -1, 1)
    toward = np.where(sit["lane"] == 1, -1, np.where(sit["lane"] == -1, 1, toward))
    outward = np.sign(sit["lane"])
    ctx = {
        "env_side": env_side,
        "free_side": free_side,
        "toward": toward,
        "outward": outward,
        "v_env": env0[:, 3] * np.sin(env0[:, 2]),
    }
    for name in MANOEUVRES:
        k = names == name
        if k.any():
            _PARAMS[name](p, k, u[:, k], v[k], lane_x[k], ctx)
    p.x2 = np.where(p.a2 < 10.0, p.x2, p.x1)
    return p


def _keep_lane(p: Plan, k, u, v, lane_x, ctx) -> None:
    p.v1[k] = 0.3 + 0.7 * u[3]


def _speed_up(p: Plan, k, u, v, lane_x, ctx) -> None:
    lo = np.minimum(v + 0.2, 1.0)
    p.v1[k] = lo + (1.0 - lo) * u[3]
    p.e[k] = 1.5 + 1.5 * u[5]


def _brake(p: Plan, k, u, v, lane_x, ctx) -> None:
    hi = np.maximum(v - 0.25, MIN_SPEED)
    p.v1[k] = MIN_SPEED + (hi - MIN_SPEED) * u[3]
    p.e[k] = 1.0 + 1.5 * u[5]


def _lane_change(p: Plan, k, u, lane_x, side) -> None:
    p.x1[k] = lane_x + side * LANE_WIDTH + 0.02 * (u[0] - 0.5)
    p.a1[k] = 1.5 * u[1]
    p.d1[k] = 2.0 + 1.0 * u[2]
    p.gated[k] = True


def _change_left(p: Plan, k, u, v, lane_x, ctx) -> None:
    _lane_change(p, k, u, lane_x, -1)


def _change_right(p: Plan, k, u, v, lane_x, ctx) -> None:
    _lane_change(p, k, u, lane_x, 1)


def _follow(p: Plan, k, u, v, lane_x, ctx) -> None:
    p.v1[k] = 1.0
    p.b[k] = 0.0
    p.e[k] = 1.0
    p.headway[k] = 0.2 + 0.7 * u[3]
    p.min_gap[k] = 0.03 + 0.05 * u[4]


def _overtake(p: Plan, k, u, v, lane_x, ctx) -> None:
    _lane_change(p, k, u, lane_x, ctx["free_side"][k])
    p.a1[k] = 0.8 * u[1]
    p.d1[k] = 1.8 + 0.8 * u[2]
    p.v1[k] = 0.85 + 0.15 * u[3]
    p.b[k] = 0.0
    p.e[k] = 1.0 + 1.5 * u[5]


def _merge_behind(p: Plan, k, u, v, lane_x, ctx) -> None:
    _lane_change(p, k, u, lane_x, ctx["env_side"][k])
    p.a1[k] = 0.5 + 1.5 * u[1]
    p.v1[k] = np.clip(ctx["v_env"][k] - 0.1 - 0.25 * u[3], MIN_SPEED, 1.0)
    p.b[k] = 0.0


def _merge_in_front(p: Plan, k, u, v, lane_x, ctx) -> None:
    _lane_change(p, k, u, lane_x, ctx["env_side"][k])
    p.a1[k] = 0.5 + 1.5 * u[1]
    p.v1[k] = np.clip(ctx["v_env"][k] + 0.15 + 0.25 * u[3], 0.3, 1.0)
    p.b[k] = 0.0


def _out_and_back(p: Plan, k, u, lane_x, offset, d1, hold) -> None:
    p.x1[k] = lane_x + offset
    p.a1[k] = 1.2 * u[1]
    p.d1[k] = d1
    p.a2[k] = p.a1[k] + d1 + hold
    p.d2[k] = np.minimum(1.2 + 0.8 * u[7], 4.8 - p.a2[k])
    p.x2[k] = lane_x + 0.01 * (u[0] - 0.5)


def _hesitate(p: Plan, k, u, v, lane_x, ctx) -> None:
    offset = ctx["toward"][k] * (0.08 + 0.03 * u[0])
    _out_and_back(p, k, u, lane_x, offset, 1.3 + 0.5 * u[2], 0.2 + 0.4 * u[4])


def _nudge(p: Plan, k, u, v, lane_x, ctx) -> None:
    direction = np.where(u[5] < 0.5, -1, 1)
    outer = direction == ctx["outward"][k]
    amp = np.where(outer, 0.02 + 0.015 * u[0], 0.025 + 0.025 * u[0])
    _out_and_back(p, k, u, lane_x, direction * amp, 1.0 + 0.8 * u[2], 0.3 + 1.0 * u[4])
    keep = u[3] < 0.4  # some nudges stay off-centre to the end
    p.a2[k] = np.where(keep, 10.0, p.a2[k])


def _drift(p: Plan, k, u, v, lane_x, ctx) -> None:
    side = ctx["outward"][k]
    peak = side * (0.27 + 0.025 * u[0])
    _out_and_back(p, k, u, lane_x, peak - lane_x, 1.2 + 0.6 * u[2], 0.2 + 0.4 * u[4])
    p.a1[k] = 0.5 * u[1]  # back on the asphalt well before the segment ends
    p.a2[k] = p.a1[k] + 1.2 + 0.6 * u[2] + 0.2 + 0.4 * u[4]
    p.d2[k] = 1.2 + 0.6 * u[7]
    p.drift[k] = True
    p.v1[k] = np.clip(v + 0.1 * (u[3] - 0.5), 0.3, 1.0)


_PARAMS = {
    "keep_lane": _keep_lane,
    "speed_up": _speed_up,
    "brake": _brake,
    "change_lane_left": _change_left,
    "change_lane_right": _change_right,
    "follow": _follow,
    "overtake": _overtake,
    "merge_behind": _merge_behind,
    "merge_in_front": _merge_in_front,
    "hesitate": _hesitate,
    "nudge": _nudge,
    "drift_shoulder": _drift,
}


def _speed_goal(p: Plan, t_end: float, ego: np.ndarray, env: np.ndarray) -> np.ndarray:
    """Speed at the interval's end: the reference, capped behind E when E is in the path."""
    goal = p.v_ref(np.full(len(ego), t_end))
    x_next = p.x_ref(np.full(len(ego), t_end))
    lateral = np.minimum(np.abs(env[:, 0] - ego[:, 0]), np.abs(env[:, 0] - x_next))
    dy = env[:, 1] - ego[:, 1]
    in_path = (lateral < CAR_WIDTH + 0.05) & (dy > 0)
    gap = dy - CAR_LENGTH
    v_env = env[:, 3] * np.sin(env[:, 2])
    wanted = p.min_gap + p.headway * np.maximum(ego[:, 3], 0.0)
    cap = np.maximum(v_env + (gap - wanted) / 1.5, 0.0)
    follow = p.manoeuvre == MANOEUVRES.index("follow")
    goal = np.where(follow & in_path, cap, goal)
    return np.clip(np.where(in_path, np.minimum(goal, cap), goal), 0.0, 1.0)


def _gate(p: Plan, t: float, ego: np.ndarray, env: np.ndarray) -> None:
    """Postpone lane changes into E's lane while E is (or soon will be) alongside."""
    progress = (t - p.a1) / p.d1
    target_lane = np.abs(env[:, 0] - p.x1) < 0.11
    dy = env[:, 1] - ego[:, 1]
    closing = env[:, 3] * np.sin(env[:, 2]) - ego[:, 3] * np.sin(ego[:, 2])
    horizon = np.linspace(0.0, 2.0, 9)[:, None]
    near = np.abs(dy + closing * horizon).min(axis=0) < MERGE_CLEARANCE
    wait = p.gated & target_lane & near & (progress < 0.35) & (t + INTERVAL_S > p.a1)
    p.a1 = np.where(wait, np.maximum(p.a1, t) + INTERVAL_S, p.a1)


def _steer(p: Plan, t: float, ego: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Best steering value over the next interval (grid search refined by a parabola)."""
    grid = STEER_GRID
    controls = np.stack(np.broadcast_arrays(grid[None, :], accel[:, None]), axis=-1)
    states = rollout(ego[:, None, :], controls[:, :, None, :])  # (m, G, 11, 4)
    cost = _steer_cost(p, t, states)
    best = cost.argmin(axis=1)
    inner = np.clip(best, 1, len(grid) - 2)
    rows = np.arange(len(ego))
    c0, c1, c2 = (cost[rows, inner + d] for d in (-1, 0, 1))
    curvature = c0 - 2 * c1 + c2
    step = grid[1] - grid[0]
    shift = np.where(curvature > 1e-12, 0.5 * (c0 - c2) / np.maximum(curvature, 1e-12), 0.0)
    refined = grid[inner] + np.clip(shift, -0.5, 0.5) * step
    smooth = (best == inner) & (np.maximum(c0, c2) < 1.0)  # no penalty next to the minimum
    return np.where(smooth, refined, grid[best])


def _steer_cost(p: Plan, t: float, states: np.ndarray) -> np.ndarray:
    """Score (m, G) of candidate interval rollouts (m, G, 11, 4)."""
    times = t + DT * np.arange(states.shape[2])
    x_ref = p.x_ref(times[None, None, :] + np.zeros(states.shape[:2])[..., None])
    x, theta, v = states[..., 0], states[..., 2], states[..., 3]
    err = np.mean((x - x_ref) ** 2, axis=-1)
    end = states[:, :, -1]
    x_far = end[..., 0] + PREVIEW * end[..., 3] * np.cos(end[..., 2])
    far_ref = p.x_ref(np.full(states.shape[:2], times[-1] + PREVIEW))
    err = err + (x_far - far_ref) ** 2
    dev = np.abs(theta - np.pi / 2)
    half = 0.5 * CAR_LENGTH * np.abs(np.cos(theta)) + 0.5 * CAR_WIDTH * np.abs(np.sin(theta))
    limit = np.where(p.drift, ROAD_HALF_WIDTH, ASPHALT_HALF_WIDTH)[:, None, None] - 0.004
    out = np.maximum(np.abs(x) + half - limit, 0.0).max(axis=-1)
    turned = np.maximum(dev - MAX_HEADING, 0.0).max(axis=-1)
    del v
    return err + 100.0 * out + 10.0 * turned


def plan_controls(
    plan: Plan, ego0: np.ndarray, env0: np.ndarray, family: np.ndarray, params: np.ndarray
) -> np.ndarray:
    """Closed-loop controls that carry out ``plan`` from the given start states.

    Args:
        plan: m manoeuvres (``make_plan``); modified in place where lane changes wait.
        ego0, env0: (m, 4) start states; family, params: E's family and parameters.

    Returns:
        (m, INTERVALS, 2) float32-quantised controls in [−1, 1].
    """
    m = len(ego0)
    controls = np.zeros((m, INTERVALS, 2))
    ego_path = [np.asarray(ego0, dtype=float)[:, None, :]]
    ego, env = ego_path[0][:, 0], np.asarray(env0, dtype=float)
    for k in range(INTERVALS):
        t = k * INTERVAL_S
        _gate(plan, t, ego, env)
        goal = _speed_goal(plan, t + INTERVAL_S, ego, env)
        accel = np.clip((goal - ego[:, 3] * _DECAY) / (1.0 - _DECAY), -1.0, 1.0)
        steer = _steer(plan, t, ego, accel)
        controls[:, k] = quantise(np.clip(np.stack([steer, accel], axis=-1), -1.0, 1.0))
        seg = rollout(ego, controls[:, k : k + 1])
        ego_path.append(seg[:, 1:])
        ego = seg[:, -1]
        if k + 1 < INTERVALS:
            env = env_segment(env0, np.concatenate(ego_path, axis=1), family, params)[:, -1]
    return controls


def sample_segments(
    ego0: np.ndarray,
    env0: np.ndarray,
    family: np.ndarray,
    params: np.ndarray,
    rng: np.random.Generator,
    drift_fraction: float = DRIFT_FRACTION,
    avoid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw a manoeuvre for each start and the controls that carry it out.

    Args:
        ego0, env0: (m, 4) start states of the ego and environment car.
        family, params: (m,) E's family indices and (m, 4) parameters.
        drift_fraction: probability of a shoulder drift where one is possible.
        avoid: optional (m,) manoeuvre index per row to avoid (−1: none), e.g. the label of
            the other option of the same sub-query, so that the two options differ.

    Returns:
        (manoeuvre (m,) int8 index into ``MANOEUVRES``, controls (m, INTERVALS, 2)).
    """
    ego0 = np.asarray(ego0, dtype=float)
    env0 = np.asarray(env0, dtype=float)
    manoeuvre = choose_manoeuvres(ego0, env0, rng, drift_fraction, avoid)
    plan = make_plan(manoeuvre, ego0, env0, rng)
    controls = plan_controls(plan, ego0, env0, np.asarray(family), np.asarray(params))
    return manoeuvre.astype(np.int8), controls
