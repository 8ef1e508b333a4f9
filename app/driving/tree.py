"""The binary tree of segments of hierarchical queries, simulated level by level.

Nodes are in heap order: node 0 is q0; the two options continuing node p are nodes 2p + 1
(option A) and 2p + 2 (option B). With s sub-queries a query has 2^(s+1) − 1 nodes; node n is
at level ⌊log2(n + 1)⌋ (q0 is level 0, sub-query i is level i).

Every node's ego segment starts at its parent's last ego state, and its environment-car segment
(``scenarios.env_segment``'s law, reacting to that node's ego states) at the parent's last
environment-car state; both cars are simulated by the compiled ``compiled.world.simulate_segments``
(equal to ``dynamics.rollout`` + ``scenarios.env_segment`` to ~1e-12).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.driving.compiled.world import simulate_segments
from app.driving.dynamics import STEPS_PER_INTERVAL
from app.driving.features import raw_features
from app.driving.scenarios import Scenarios

_simulate = simulate_segments
"""(ego0, controls, env0, family, params) -> (ego, env) states of a batch of segments; the
bench replaces it with the numpy pair to compare (scripts/bench_planner.py)."""


def n_nodes(subqueries: int) -> int:
    """Number of segments 2^(s+1) − 1 of a query with s sub-queries."""
    return 2 ** (subqueries + 1) - 1


def parent(node: int) -> int:
    """Heap parent (node − 1) // 2 of a node > 0."""
    return (node - 1) // 2


def level(node: int) -> int:
    """Sub-query index of a node (0 for q0)."""
    return (node + 1).bit_length() - 1


def level_nodes(lvl: int) -> range:
    """Nodes of one level: 2^l − 1, …, 2^(l+1) − 2."""
    return range(2**lvl - 1, 2 ** (lvl + 1) - 1)


def path_to(node: int) -> list[int]:
    """Nodes from q0 down to ``node`` inclusive."""
    path = [node]
    while path[-1] > 0:
        path.append(parent(path[-1]))
    return path[::-1]


def node_label(node: int) -> str:
    """Human-readable name: "q0", "q1A", "q1B", "q2A|A" (q2A after q1A), "q2B|B", …"""
    if node == 0:
        return "q0"
    letters = ["A" if n % 2 == 1 else "B" for n in path_to(node)[1:]]
    label = f"q{level(node)}{letters[-1]}"
    return label + ("|" + "".join(letters[:-1]) if len(letters) > 1 else "")


@dataclass
class TreeResult:
    """Simulated query trees of m queries.

    Attributes:
        raw: (m, nodes, d) raw features per node.
        ego_end, env_end: (m, nodes, 4) last ego / environment state of each node.
        ego_states, env_states: (m, nodes, STEPS + 1, 4) full states, if kept, else None.
    """

    raw: np.ndarray
    ego_end: np.ndarray
    env_end: np.ndarray
    ego_states: np.ndarray | None = None
    env_states: np.ndarray | None = None


ControlSampler = Callable[[np.ndarray], np.ndarray]


def simulate_tree(
    scen: Scenarios,
    controls: np.ndarray,
    subqueries: int,
    *,
    sampler: ControlSampler | None = None,
    keep_states: bool = False,
) -> TreeResult:
    """Simulate every segment of m queries, vectorised over queries and nodes of a level.

    Args:
        scen: m scenarios (families, parameters, initial states).
        controls: (m, nodes, INTERVALS, 2) ego controls in heap order. With ``sampler``, each
            level's controls are first replaced by ``sampler(start_states)`` (in place),
            where start_states is (m·nodes_in_level, 4), query-major (row = query·k + j for
            the level's j-th node).
        subqueries: s.
        keep_states: also return the full state arrays.
    """
    m, nodes = len(scen), n_nodes(subqueries)
    ego_end = np.empty((m, nodes, 4))
    env_end = np.empty((m, nodes, 4))
    raw = np.empty((m, nodes, 5))
    n_states = controls.shape[-2] * STEPS_PER_INTERVAL + 1 if keep_states else 0
    kept = [np.empty((m, nodes, n_states, 4)) for _ in range(2)]
    for lvl in range(subqueries + 1):
        idx = np.array(level_nodes(lvl))
        if lvl == 0:
            ego0, env0 = scen.ego0[:, None], scen.env0[:, None]
        else:
            ego0, env0 = ego_end[:, (idx - 1) // 2], env_end[:, (idx - 1) // 2]
        ego0, env0 = ego0.reshape(-1, 4), env0.reshape(-1, 4)  # query-major rows
        if sampler is not None:
            drawn = sampler(ego0).reshape(m, len(idx), *controls.shape[-2:])
            controls[:, idx] = drawn
        family = np.repeat(scen.family, len(idx))
        params = np.repeat(scen.params, len(idx), axis=0)
        ego, env = _simulate(
            ego0, controls[:, idx].reshape(-1, *controls.shape[-2:]), env0, family, params
        )
        shape = (m, len(idx))
        raw[:, idx] = raw_features(ego, env).reshape(*shape, -1)
        ego_end[:, idx] = ego[:, -1].reshape(*shape, 4)
        env_end[:, idx] = env[:, -1].reshape(*shape, 4)
        if keep_states:
            kept[0][:, idx] = ego.reshape(*shape, *ego.shape[1:])
            kept[1][:, idx] = env.reshape(*shape, *env.shape[1:])
    if not keep_states:
        return TreeResult(raw, ego_end, env_end)
    return TreeResult(raw, ego_end, env_end, kept[0], kept[1])
