"""Growing query trees of credible segments: manoeuvres, acceptance checks and redraws.

The builder of ``app.driving.querydb`` keeps every query's per-node controls, manoeuvre
labels, raw features and end states in a ``Forest`` and fills the nodes level by level
(``grow``): each node's manoeuvre starts at its parent's last ego and environment-car
states (``sampling.sample_segments``), is simulated exactly as ``tree.simulate_tree`` does
(the compiled ``compiled.world.simulate_segments``),
and is accepted only if (``acceptable``):

- the ego car's footprint stays on the asphalt, or, for a labelled ``drift_shoulder``
  segment, on the road (shoulder included) and back on the asphalt at the segment's end;
- the ego's heading stays within ``MAX_ACCEPTED_HEADING`` of the road direction;
- the two cars' footprints keep at least ``Forest.min_clearance`` apart in every state
  (``rdyn build-queries --min-clearance``; ``MIN_CLEARANCE`` = 0.01 by default), so they never
  overlap or touch;
- the environment car stays on the road within 45° of the road direction.

A rejected node is redrawn (a new manoeuvre) from the same start, up to
``MAX_SEGMENT_ATTEMPTS`` times; a query with a node that cannot be filled is reported as
failed, and the caller redraws its scenario and all its nodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.driving.compiled.world import simulate_segments
from app.driving.dynamics import INTERVALS
from app.driving.features import raw_features
from app.driving.quality import (
    MAX_ACCEPTED_HEADING,
    MAX_ENV_HEADING,
    MIN_CLEARANCE,
    segment_quality,
)
from app.driving.sampling import MANOEUVRES, sample_segments
from app.driving.scenarios import Scenarios
from app.driving.tree import level_nodes, n_nodes

MAX_SEGMENT_ATTEMPTS = 15
_DRIFT = MANOEUVRES.index("drift_shoulder")


@dataclass
class Forest:
    """Per-node arrays of n query trees (heap order), filled by ``grow``."""

    scen: Scenarios
    controls: np.ndarray  # (n, nodes, INTERVALS, 2)
    manoeuvre: np.ndarray  # (n, nodes) int8
    raw: np.ndarray  # (n, nodes, 5)
    ego_end: np.ndarray  # (n, nodes, 4)
    env_end: np.ndarray  # (n, nodes, 4)
    min_clearance: float = MIN_CLEARANCE  # the footprint gap every accepted segment keeps

    @classmethod
    def empty(cls, scen: Scenarios, subqueries: int) -> Forest:
        n, nodes = len(scen), n_nodes(subqueries)
        return cls(
            scen,
            np.zeros((n, nodes, INTERVALS, 2)),
            np.zeros((n, nodes), dtype=np.int8),
            np.zeros((n, nodes, 5)),
            np.zeros((n, nodes, 4)),
            np.zeros((n, nodes, 4)),
        )

    @property
    def subqueries(self) -> int:
        return (self.controls.shape[1] + 1).bit_length() - 2


def acceptable(
    ego: np.ndarray, env: np.ndarray, manoeuvre: np.ndarray, min_clearance: float = MIN_CLEARANCE
) -> np.ndarray:
    """Which segments (m, T, 4) × 2 pass the checks in the module docstring, (m,) bool, the
    cars' footprints at least ``min_clearance`` apart."""
    q = segment_quality(ego, env)
    drift = np.asarray(manoeuvre) == _DRIFT
    road = np.where(drift, q["on_road"] & q["ends_on_asphalt"], q["on_asphalt"])
    return (
        road
        & (q["max_heading"] <= MAX_ACCEPTED_HEADING)
        & (q["min_gap"] >= min_clearance)
        & q["env_on_road"]
        & (q["env_max_heading"] <= MAX_ENV_HEADING)
    )


def descendants(subqueries: int) -> np.ndarray:
    """(nodes, nodes) bool: entry [p, n] is True when n is p or lies below p."""
    nodes = n_nodes(subqueries)
    below = np.eye(nodes, dtype=bool)
    for n in range(nodes - 1, 0, -1):
        below[(n - 1) // 2] |= below[n]
    return below


def grow(forest: Forest, mask: np.ndarray, rng: np.random.Generator, drift: float) -> np.ndarray:
    """Draw new segments for the nodes in ``mask`` (n, nodes), top level first, in place.

    ``mask`` must hold every descendant of a masked node (``descendants``). Returns the (n,)
    bool mask of queries in which some node could not be filled (their arrays are partial).
    """
    failed = np.zeros(len(forest.scen), dtype=bool)
    for lvl in range(forest.subqueries + 1):
        idx = np.array(level_nodes(lvl))
        # Options A (odd nodes) first, then B avoiding its sibling's manoeuvre.
        for side in (1, 0) if lvl > 0 else (0,):
            cols = idx[idx % 2 == side] if lvl > 0 else idx
            q, j = np.nonzero(mask[:, cols] & ~failed[:, None])
            if q.size:
                failed |= _fill(forest, q, cols[j], lvl, rng, drift)
    return failed


def _fill(forest: Forest, q, node, lvl, rng, drift) -> np.ndarray:
    """Fill nodes (q, node) of one level; return the (n,) mask of queries that failed."""
    if lvl == 0:
        ego0, env0 = forest.scen.ego0[q], forest.scen.env0[q]
        avoid = np.full(q.size, -1)
    else:
        ego0, env0 = forest.ego_end[q, (node - 1) // 2], forest.env_end[q, (node - 1) // 2]
        sibling = np.where(node % 2 == 0, node - 1, node + 1)
        avoid = np.where(node % 2 == 0, forest.manoeuvre[q, sibling], -1)
    pending = np.arange(q.size)
    for _ in range(MAX_SEGMENT_ATTEMPTS):
        pending = _attempt(forest, q, node, ego0, env0, avoid, pending, rng, drift)
        if pending.size == 0:
            break
    failed = np.zeros(len(forest.scen), dtype=bool)
    failed[q[pending]] = True
    return failed


def _attempt(forest, q, node, ego0, env0, avoid, pending, rng, drift) -> np.ndarray:
    """Draw and simulate the pending rows once; store the accepted ones, return the rest."""
    qs, ns = q[pending], node[pending]
    family, params = forest.scen.family[qs], forest.scen.params[qs]
    manoeuvre, controls = sample_segments(
        ego0[pending], env0[pending], family, params, rng, drift, avoid[pending]
    )
    ego, env = simulate_segments(ego0[pending], controls, env0[pending], family, params)
    ok = acceptable(ego, env, manoeuvre, forest.min_clearance)
    qa, na = qs[ok], ns[ok]
    forest.controls[qa, na] = controls[ok]
    forest.manoeuvre[qa, na] = manoeuvre[ok]
    forest.raw[qa, na] = raw_features(ego[ok], env[ok])
    forest.ego_end[qa, na] = ego[ok, -1]
    forest.env_end[qa, na] = env[ok, -1]
    return pending[~ok]
