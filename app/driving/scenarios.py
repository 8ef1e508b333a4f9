"""Environment-car scenario families: random initial states and the car's reactive behaviour.

The environment car E uses the same dynamics and control bounds as the ego car and reacts to
it: its control at step t is a smooth feedback law of its own state and the ego's state at
step t (no look-ahead). So the two options of a sub-query generally show different E
trajectories (E reacts to what the ego does), every tree node has its own E states, and each
node's E starts at its parent's last E state (E is continuous across a query's segments).

Controller (E at (x, y, θ, v); ego at (x_e, y_e, θ_e, v_e); all per step):
    s   = sigmoid((y − y_e − gap) / 0.04)                      (→ 1 once E is ``gap`` ahead)
    s'  = max(s, sigmoid((0.08 − |x − x_e|) / 0.01))           (→ 1 also once in the ego's lane)
    x*  = x_from + s·(x_to − x_from)   (s' for cut_in)         (target lateral position)
    v*  = speed + s'·(speed_after − speed)   (so a car that has cut in stays in the ego's lane
          at speed_after even when the ego closes up again), or, when following, moved towards
          v_follow = clip(v_e sin θ_e + K_P·(y_e − gap − y), 0, speed)
    and capped (softly, when E is in the ego's lane behind it) so that E does not close to
    less than ``MIN_FOLLOW_GAP`` behind the ego;
    θ*  = π/2 − clip(K_X·(x* − x) / max(v, 0.3), ±0.5)
    u_s = clip(K_θ·(θ* − θ) / max(v, 0.3), ±1),   u_a = clip(v* + K_V·(v* − v), ±1).

Families ("own lane" = E's nearest lane at the segment start; "side lane" = the lane next to
the ego's on side ±1, mirrored at the road edge; "ego x" = the ego's current x clipped to the
outer lane centres):
- cut_in: starts beside or just behind the ego in the side lane, fast; once ``gap`` ahead of
  the ego it steers from its own lane to the ego x and brakes to ``speed_after``.
- slow_leader: ahead in the ego's lane; holds its own lane at a low ``speed``.
- yielding: in the side lane, level or a little ahead, cruising at ``speed``; when the ego
  edges towards its lane (closer than ``YIELD_INTENT`` laterally) and it is not clearly ahead,
  it drops back to ``gap`` behind the ego so the ego can merge in front of it.
- tailgater: behind in the ego's lane; tracks the ego x and holds a short ``gap`` behind it.
- overtaker: behind in the ego's lane, fast; pulls out into the side lane, passes, and returns
  to the ego's (start) lane once ``gap`` ahead.
Parameter ranges (uniform) are in ``FAMILY_SPECS`` and listed in docs/driving.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.driving.dynamics import DT, LANE_WIDTH, footprint_gap, nearest_lane

FAMILIES = ("cut_in", "slow_leader", "yielding", "tailgater", "overtaker")
PARAM_NAMES = ("side", "gap", "speed", "speed_after")
"""Columns of a scenario's parameter vector."""
# Uniform ranges. lane: E's start lane ("same" as the ego's or the "side" lane); dy: E's start
# y minus the ego's; v0: E's start speed is its ``speed`` or the ego's start speed ("ego");
# speed_after None means equal to speed. dy ranges reach into overlap on purpose: such
# starts (and any closer than START_CLEARANCE) are rejected and redrawn.
FAMILY_SPECS: dict[str, dict] = {
    "cut_in": dict(lane="side", dy=(-0.35, 0.05), v0="speed", gap=(0.15, 0.35),
                   speed=(0.8, 1.0), speed_after=(0.2, 0.5)),
    "slow_leader": dict(lane="same", dy=(0.4, 1.0), v0="speed", gap=(0.0, 0.0),
                        speed=(0.15, 0.45), speed_after=None),
    "yielding": dict(lane="side", dy=(-0.05, 0.3), v0="speed", gap=(0.25, 0.5),
                     speed=(0.5, 0.9), speed_after=None),
    "tailgater": dict(lane="same", dy=(-0.6, -0.12), v0="ego", gap=(0.18, 0.26),
                      speed=(0.7, 1.0), speed_after=None),
    "overtaker": dict(lane="same", dy=(-0.8, -0.35), v0="ego", gap=(0.3, 0.5),
                      speed=(0.9, 1.0), speed_after=None),
}  # fmt: skip
EGO_SPEED = (0.3, 0.7)
"""Range of the ego car's initial speed."""
EGO_JITTER = (0.02, 0.05)
"""Half-ranges of the ego's initial lateral offset from its lane centre and heading noise."""
K_X, K_THETA, K_V, K_P = 1.0, 3.0, 1.0, 1.0
YIELD_INTENT = 0.11
"""Lateral ego–lane distance below which a yielding car reads a merge (lane width 0.17)."""
YIELD_AHEAD = 0.35
"""A yielding car further ahead of the ego than this does not drop back."""
MIN_FOLLOW_GAP = 0.17
"""Smallest centre distance E keeps behind the ego in its lane (car length 0.15)."""
MAX_REJECTION_ROUNDS = 100
START_CLEARANCE = 0.04
"""Smallest footprint gap between the two cars in an initial state (road units)."""


@dataclass(frozen=True)
class Scenarios:
    """Initial states and environment-car parameters of n queries.

    Attributes:
        family: (n,) int index into ``FAMILIES``.
        params: (n, 4) parameters, columns ``PARAM_NAMES``.
        ego0, env0: (n, 4) initial states of the ego and environment car.
    """

    family: np.ndarray
    params: np.ndarray
    ego0: np.ndarray
    env0: np.ndarray

    def take(self, index: np.ndarray) -> Scenarios:
        """The scenarios at ``index`` (any numpy index)."""
        return Scenarios(self.family[index], self.params[index], self.ego0[index], self.env0[index])

    def __len__(self) -> int:
        return len(self.family)


def side_lane(ego_lane: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Lane index next to ``ego_lane`` on ``side`` (±1), mirrored when that is off the road."""
    lane = ego_lane + np.where(side >= 0, 1, -1)
    return np.where(np.abs(lane) > 1, 2 * ego_lane - lane, lane)


def _draw(family: np.ndarray, rng: np.random.Generator) -> Scenarios:
    """Draw initial states and parameters for the given families (no rejection)."""
    n = len(family)
    ego_lane = rng.integers(-1, 2, size=n)
    ego0 = np.stack(
        [
            ego_lane * LANE_WIDTH + rng.uniform(-EGO_JITTER[0], EGO_JITTER[0], n),
            np.zeros(n),
            np.pi / 2 + rng.uniform(-EGO_JITTER[1], EGO_JITTER[1], n),
            rng.uniform(*EGO_SPEED, n),
        ],
        axis=-1,
    )
    params = np.zeros((n, len(PARAM_NAMES)))
    env0 = np.zeros((n, 4))
    side = rng.choice([-1.0, 1.0], size=n)
    u = rng.uniform(size=(n, 4))
    for f, name in enumerate(FAMILIES):
        spec, m = FAMILY_SPECS[name], family == f
        lo_hi = [spec["gap"], spec["speed"], spec["speed_after"] or spec["speed"], spec["dy"]]
        gap, speed, after, dy = (lo + (hi - lo) * u[m, i] for i, (lo, hi) in enumerate(lo_hi))
        if spec["speed_after"] is None:
            after = speed
        lane = ego_lane[m] if spec["lane"] == "same" else side_lane(ego_lane[m], side[m])
        params[m] = np.stack([side[m], gap, speed, after], axis=-1)
        v0 = speed if spec["v0"] == "speed" else ego0[m, 3]
        heading = np.full(m.sum(), np.pi / 2)
        env0[m] = np.stack([lane * LANE_WIDTH, ego0[m, 1] + dy, heading, v0], axis=-1)
    return Scenarios(family.astype(np.int8), params, ego0, env0)


def sample_scenarios(n: int, rng: np.random.Generator) -> Scenarios:
    """Draw n scenarios, families balanced (each family n // 5 or n // 5 + 1 times, shuffled).

    Initial states in which the two cars' footprints are closer than ``START_CLEARANCE``
    (overlap included) are rejected and redrawn.
    """
    return draw_scenarios(rng.permutation(np.arange(n) % len(FAMILIES)), rng)


def draw_scenarios(family: np.ndarray, rng: np.random.Generator) -> Scenarios:
    """Draw initial states and parameters for the given (n,) family indices, rejecting
    starts closer than ``START_CLEARANCE``."""
    family = np.asarray(family)
    scen = _draw(family, rng)
    for _ in range(MAX_REJECTION_ROUNDS):
        bad = np.flatnonzero(footprint_gap(scen.ego0, scen.env0) < START_CLEARANCE)
        if bad.size == 0:
            return scen
        redo = _draw(family[bad], rng)
        for field in ("params", "ego0", "env0"):
            getattr(scen, field)[bad] = getattr(redo, field)
    raise RuntimeError("could not draw collision-free initial states")


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def _clip(a: np.ndarray, lo, hi) -> np.ndarray:
    """np.clip without its per-call overhead (this runs in the inner loop)."""
    return np.minimum(np.maximum(a, lo), hi)


@dataclass(frozen=True)
class _SegmentPlan:
    """Per-segment constants of the controller, (M,) arrays fixed at the segment start."""

    x_from: np.ndarray  # fixed lateral targets (road units)
    x_to: np.ndarray
    from_ego: np.ndarray  # bool: the target is the ego x instead
    to_ego: np.ndarray
    x_own: np.ndarray  # E's own lane centre
    follow: np.ndarray  # 1.0 for a tailgater
    yields: np.ndarray  # 1.0 for a yielding car
    latch: np.ndarray  # 1.0 for a cut-in car: once in the ego's lane it stays there
    gap: np.ndarray
    speed: np.ndarray
    after: np.ndarray


def _segment_plan(env0: np.ndarray, ego0: np.ndarray, family: np.ndarray, params: np.ndarray):
    """The controller's constants from the segment's start states."""
    ego_lane = nearest_lane(ego0[:, 0])
    own_lane = nearest_lane(env0[:, 0])
    names = np.array(FAMILIES)[family]
    overtaker = names == "overtaker"
    return _SegmentPlan(
        x_from=np.where(overtaker, side_lane(ego_lane, params[:, 0]), own_lane) * LANE_WIDTH,
        x_to=np.where(overtaker, ego_lane, own_lane) * LANE_WIDTH,
        from_ego=names == "tailgater",
        to_ego=np.isin(names, ["cut_in", "tailgater"]),
        x_own=own_lane * LANE_WIDTH,
        follow=(names == "tailgater").astype(float),
        yields=(names == "yielding").astype(float),
        latch=(names == "cut_in").astype(float),
        gap=params[:, 1],
        speed=params[:, 2],
        after=params[:, 3],
    )


def _target_speed(plan: _SegmentPlan, x, y, ego_x, ego_y, ego_fwd, merged):
    """Target speed v* of the environment car at one step (see the module docstring)."""
    v_follow = _clip(ego_fwd + K_P * (ego_y - plan.gap - y), 0.0, plan.speed)
    # A yielding car drops back only when the ego edges towards its lane and it is not ahead.
    intent = _sigmoid((YIELD_INTENT - np.abs(ego_x - plan.x_own)) / 0.01)
    not_ahead = _sigmoid((YIELD_AHEAD - (y - ego_y)) / 0.05)
    follow = plan.follow + plan.yields * intent * not_ahead
    v_target = plan.speed + merged * (plan.after - plan.speed)
    v_target = v_target + follow * (v_follow - v_target)
    # Any family keeps MIN_FOLLOW_GAP behind the ego when in its lane behind it.
    close = _sigmoid((0.12 - np.abs(x - ego_x)) / 0.02) * _sigmoid((ego_y - y) / 0.02)
    v_safe = np.maximum(ego_fwd + K_P * (ego_y - y - MIN_FOLLOW_GAP), 0.0)
    return v_target - close * np.maximum(v_target - v_safe, 0.0)


def env_segment(
    env0: np.ndarray, ego_states: np.ndarray, family: np.ndarray, params: np.ndarray
) -> np.ndarray:
    """Simulate the environment car over one segment, reacting to the ego car.

    The car's control at step t depends only on its own state and the ego's state at step t
    (causal); see the module docstring for the law. Explicit Euler as in ``dynamics.step``.

    Args:
        env0: (M, 4) environment-car states at the segment start.
        ego_states: (M, T, 4) ego states over the segment (T = STEPS + 1).
        family: (M,) family indices; params: (M, 4) parameters (``PARAM_NAMES``).

    Returns:
        (M, T, 4) environment-car states; row 0 is ``env0``.
    """
    env0 = np.asarray(env0, dtype=float)
    ego = np.ascontiguousarray(np.moveaxis(np.asarray(ego_states, dtype=float), -1, 0))
    plan = _segment_plan(env0, ego[:, :, 0].T, np.asarray(family), np.asarray(params))
    ego_fwd = ego[3] * np.sin(ego[2])
    out = np.empty((4, ego.shape[2], ego.shape[1]))
    x, y, theta, v = out[:, 0] = env0.T
    for t in range(ego.shape[2] - 1):
        ego_x, ego_y = ego[0, :, t], ego[1, :, t]
        lane_x = _clip(ego_x, -LANE_WIDTH, LANE_WIDTH)
        s = _sigmoid((y - ego_y - plan.gap) / 0.04)
        # Once in the ego's lane (cut in), stay in it at speed_after even if the ego closes up.
        merged = np.maximum(s, _sigmoid((0.08 - np.abs(x - ego_x)) / 0.01))
        s_lateral = s + plan.latch * (merged - s)
        start = np.where(plan.from_ego, lane_x, plan.x_from)
        x_target = start + s_lateral * (np.where(plan.to_ego, lane_x, plan.x_to) - start)
        v_target = _target_speed(plan, x, y, ego_x, ego_y, ego_fwd[:, t], merged)
        v_eff = np.maximum(v, 0.3)
        theta_target = np.pi / 2 - _clip(K_X * (x_target - x) / v_eff, -0.5, 0.5)
        steer = _clip(K_THETA * (theta_target - theta) / v_eff, -1.0, 1.0)
        accel = _clip(v_target + K_V * (v_target - v), -1.0, 1.0)
        x, y, theta, v = (
            x + DT * v * np.cos(theta),
            y + DT * v * np.sin(theta),
            theta + DT * v * steer,
            v + DT * (accel - v),
        )
        out[:, t + 1] = x, y, theta, v
    return np.ascontiguousarray(out.transpose(2, 1, 0))
