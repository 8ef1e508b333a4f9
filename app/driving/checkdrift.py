"""The drifting option of an attention check: a deep, unmistakable drift onto the shoulder.

The query database's labelled ``drift_shoulder`` segments are mild on purpose (their centre
peaks at |x| 0.27–0.295, so the car crosses the solid white outer lane line by a third of its
width at most, for a moment). As an attention check that invites false screen-outs, so a check
re-plans its drifting option from the same start state with the same tracker
(``sampling.plan_controls``) and a deeper reference: the centre eases out to
``SHOULDER_PEAK`` (the shoulder lies between the white line at 0.255 and the red dashed road
edge at 0.34), holds there and eases back into the lane. A check drift counts as plain to see
when at least ``MIN_SHARE`` of the car's width is on the shoulder for ``MIN_STEPS`` steps,
its footprint never reaches the road edge, it stays within ``MAX_TURN`` of the road direction
and clear of the other car. (The whole car beyond the white line is out of reach: the shoulder,
0.085 wide, is barely wider than the car, 0.075, and the controls are constant per second.)
"""

from __future__ import annotations

import numpy as np

from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    LANE_WIDTH,
    ROAD_HALF_WIDTH,
    in_collision,
    lateral_extent,
    nearest_lane,
)
from app.driving.querydb import QueryDatabase
from app.driving.sampling import MANOEUVRES, Plan, plan_controls
from app.driving.tree import TreeResult, simulate_tree

SHOULDER_PEAK = 0.31
"""|x| the check drift's reference centre eases out to (road units)."""
MIN_SHARE = 0.5
"""Share of the car's footprint width on the shoulder that counts as driving on it."""
MIN_STEPS = 10
"""Steps (0.1 s each) the car must spend at least ``MIN_SHARE`` on the shoulder (1 s)."""
MAX_TURN = np.radians(25.0)
"""Largest heading deviation from the road direction (the query database's bar)."""


def shoulder_share(states: np.ndarray) -> np.ndarray:
    """Share in [0, 1] of the car's footprint width beyond the outer lane line, (..., 4) → (...)."""
    half = lateral_extent(states[..., 2])
    beyond = np.abs(states[..., 0]) + half - ASPHALT_HALF_WIDTH
    return np.clip(beyond, 0.0, 2 * half) / (2 * half)


def drift_plan(ego0: np.ndarray) -> Plan:
    """The deep drift's references for m start states (m, 4) in an outer lane."""
    m = len(ego0)
    lane_x = nearest_lane(ego0[:, 0]) * LANE_WIDTH
    side = np.sign(lane_x)
    return Plan(
        manoeuvre=np.full(m, MANOEUVRES.index("drift_shoulder")),
        x0=ego0[:, 0].copy(),
        x1=side * SHOULDER_PEAK,
        x2=lane_x,
        a1=np.full(m, 0.2),
        d1=np.full(m, 1.3),
        a2=np.full(m, 3.1),  # 1.6 s at the peak, then 1.5 s back into the lane
        d2=np.full(m, 1.5),
        v0=ego0[:, 3].copy(),
        v1=np.clip(ego0[:, 3], 0.3, 1.0),
        b=np.zeros(m),
        e=np.full(m, 1.5),
        headway=np.full(m, 0.7),
        min_gap=np.full(m, 0.06),
        gated=np.zeros(m, dtype=bool),
        drift=np.ones(m, dtype=bool),
    )


def check_trees(
    db: QueryDatabase, queries: np.ndarray, contexts: np.ndarray, drifting: np.ndarray
) -> TreeResult:
    """Re-simulate m database queries with node ``drifting[i]`` (a child of ``contexts[i]``)
    replaced by the deep drift planned from the end of the context: (m,) int arrays; the
    result keeps all states ((m, nodes, STEPS + 1, 4))."""
    queries, contexts, drifting = (
        np.asarray(a, dtype=np.int64) for a in (queries, contexts, drifting)
    )
    scen = db.scenarios.take(queries)
    controls = db.controls[queries].astype(np.float64)
    tree = simulate_tree(scen, controls, db.subqueries)
    rows = np.arange(len(queries))
    ego0, env0 = tree.ego_end[rows, contexts], tree.env_end[rows, contexts]
    plan = drift_plan(ego0)
    controls[rows, drifting] = plan_controls(
        plan, ego0, env0, db.family[queries], db.scenario_params[queries]
    )
    return simulate_tree(scen, controls, db.subqueries, keep_states=True)


def plain_drift(ego: np.ndarray, env: np.ndarray) -> np.ndarray:
    """Whether each drifting segment (..., T, 4) is plain to see and fair: ``MIN_STEPS`` steps
    at least ``MIN_SHARE`` on the shoulder, inside the road edges, within ``MAX_TURN``, clear of
    the other car (``env``, same shape)."""
    on_shoulder = (shoulder_share(ego) >= MIN_SHARE).sum(axis=-1) >= MIN_STEPS
    outer = np.abs(ego[..., 0]) + lateral_extent(ego[..., 2])
    inside = (outer <= ROAD_HALF_WIDTH).all(axis=-1)
    straight = (np.abs(ego[..., 2] - np.pi / 2) <= MAX_TURN).all(axis=-1)
    clear = ~in_collision(ego, env).any(axis=-1)
    return on_shoulder & inside & straight & clear
