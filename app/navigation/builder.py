"""Growing navigation query trees of credible segments, level by level, with redraws.

Like the driving builder (``app.driving.builder``): a ``Forest`` keeps each query's scenario
and per-node manoeuvres, parameters, raw features and end states; ``grow`` fills masked nodes
top level first (options A, then B avoiding A's manoeuvre), each from its parent's end state
(robot and pedestrians). A segment is accepted (``acceptable``) only if the robot keeps
``ROBOT_CLEARANCE`` from every pedestrian, pedestrians keep ``PED_CLEARANCE`` from each other,
and every agent stays on the floor in every state; a rejected segment is redrawn (a new
manoeuvre, the pedestrians re-simulated with it) up to ``MAX_SEGMENT_ATTEMPTS`` times, and a
query with a node that cannot be filled gets a new scenario and is regrown whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.driving.tree import level, level_nodes, n_nodes
from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.simulate import FEATURE_NAMES, raw_features, segment_checks, simulate_segments

ROBOT_CLEARANCE = 0.1
"""Smallest gap (m) between the robot's and a pedestrian's disc in an accepted segment."""
PED_CLEARANCE = 0.02
"""Smallest gap (m) between two pedestrians' discs in an accepted segment."""
MAX_SEGMENT_ATTEMPTS = 12
MAX_ROUNDS = 100
SEGMENT_SECONDS = rb.STEPS * rb.DT


@dataclass
class Forest:
    """Per-query scenarios and per-node arrays of n query trees (heap order)."""

    scen: dict[str, np.ndarray]  # pedestrians.sample_scenarios' arrays
    manoeuvre: np.ndarray  # (n, nodes) int8
    robot_params: np.ndarray  # (n, nodes, 4) float32
    raw: np.ndarray  # (n, nodes, d)
    robot_end: np.ndarray  # (n, nodes, 4)
    peds_end: np.ndarray  # (n, nodes, P, 5)

    @classmethod
    def empty(cls, scen: dict[str, np.ndarray], subqueries: int) -> Forest:
        n, nodes, p = len(scen["family"]), n_nodes(subqueries), scen["peds0"].shape[1]
        return cls(
            scen,
            np.zeros((n, nodes), dtype=np.int8),
            np.zeros((n, nodes, len(rb.PARAMS)), dtype=np.float32),
            np.zeros((n, nodes, len(FEATURE_NAMES))),
            np.zeros((n, nodes, 4)),
            np.zeros((n, nodes, p, pd.STATE_COLUMNS)),
        )

    @property
    def subqueries(self) -> int:
        return (self.manoeuvre.shape[1] + 1).bit_length() - 2


def acceptable(robot: np.ndarray, peds: np.ndarray) -> np.ndarray:
    """Which segments (B, T+1, 4), (B, P, T+1, 5) pass the module docstring's checks, (B,)."""
    c = segment_checks(robot, peds)
    return (
        (c["robot_gap"] >= ROBOT_CLEARANCE)
        & (c["ped_gap"] >= PED_CLEARANCE)
        & c["robot_on_floor"]
        & c["peds_on_floor"]
    )


def start_states(forest: Forest, q: np.ndarray, node: np.ndarray):
    """Robot (m, 4) and pedestrian (m, P, 5) start states of nodes (q, node)."""
    if np.all(node == 0):
        return forest.scen["robot0"][q], forest.scen["peds0"][q]
    par = (node - 1) // 2
    return forest.robot_end[q, par], forest.peds_end[q, par]


def grow(forest: Forest, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw new segments for the nodes in ``mask`` (n, nodes), which must hold every
    descendant of a masked node; return the (n,) mask of queries that could not be filled."""
    failed = np.zeros(len(forest.manoeuvre), dtype=bool)
    for lvl in range(forest.subqueries + 1):
        idx = np.array(level_nodes(lvl))
        for side in (1, 0) if lvl > 0 else (0,):
            cols = idx[idx % 2 == side] if lvl > 0 else idx
            q, j = np.nonzero(mask[:, cols] & ~failed[:, None])
            if q.size:
                failed |= _fill(forest, q, cols[j], rng)
    return failed


def _fill(forest: Forest, q: np.ndarray, node: np.ndarray, rng) -> np.ndarray:
    robot0, peds0 = start_states(forest, q, node)
    sibling = np.where(node % 2 == 0, node - 1, node + 1)
    avoid = np.where((node > 0) & (node % 2 == 0), forest.manoeuvre[q, sibling], -1)
    t0 = np.full(node.size, level(int(node[0])) * SEGMENT_SECONDS)  # one level per call
    pending = np.arange(q.size)
    for _ in range(MAX_SEGMENT_ATTEMPTS):
        if pending.size == 0:
            break
        qs, ns = q[pending], node[pending]
        m, params = rb.sample_manoeuvres(robot0[pending], peds0[pending], rng, avoid[pending])
        robot, peds, ctrl = simulate_segments(
            robot0[pending], params, peds0[pending], forest.scen["ped_params"][qs], t0[pending]
        )
        ok = acceptable(robot, peds)
        qa, na = qs[ok], ns[ok]
        forest.manoeuvre[qa, na] = m[ok]
        forest.robot_params[qa, na] = params[ok]
        forest.raw[qa, na] = raw_features(robot[ok], peds[ok], ctrl[ok])
        forest.robot_end[qa, na] = robot[ok, -1]
        forest.peds_end[qa, na] = peds[ok, :, -1]
        pending = pending[~ok]
    failed = np.zeros(len(forest.manoeuvre), dtype=bool)
    failed[q[pending]] = True
    return failed


def grow_all(forest: Forest, mask: np.ndarray, rng: np.random.Generator, say) -> None:
    """``grow`` the masked nodes; give failed queries new scenarios and regrow them whole."""
    failed = grow(forest, mask, rng)
    for round_ in range(1, MAX_ROUNDS + 1):
        if not failed.any():
            return
        rows = np.flatnonzero(failed)
        say(f"new scenario round {round_}: {rows.size} queries")
        redo = pd.draw_scenarios(forest.scen["family"][rows], rng)
        for name, values in redo.items():
            forest.scen[name][rows] = values
        whole = np.zeros(mask.shape, dtype=bool)
        whole[rows] = True
        failed = grow(forest, whole, rng)
    raise RuntimeError(f"queries still unfilled after {MAX_ROUNDS} rounds")
