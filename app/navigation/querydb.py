"""The navigation world's query database: build, store, load, and the clips of its nodes.

A query is a tree of 2^(s+1) − 1 segments in heap order (``app.driving.tree``'s helpers): node
0 the q0 demonstration, nodes 2p + 1 / 2p + 2 the options A / B continuing node p; the robot
and the pedestrians continue through all of them (``builder``). Features are stored raw and
scaled, standardised per feature over every trajectory (``app.driving.features.feature_scaling``);
near-duplicate sub-queries (options closer than ``min_option_distance`` in scaled space,
``app.driving.querydb.option_distance``) are redrawn with everything below them, as driving does.

The file is an .npz of what re-creates every clip exactly (scenario, per-node float32 manoeuvre
parameters), the raw features, the scaling, a JSON metadata string (``"format":
"rdyn-querydb"``, ``"world": "navigation"``) and a SHA-256 checksum over all of it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from app.driving.builder import descendants
from app.driving.features import feature_scaling, scale_features
from app.driving.querydb import near_duplicate_pairs
from app.driving.tree import level, level_nodes, n_nodes, node_label
from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.builder import (
    PED_CLEARANCE,
    ROBOT_CLEARANCE,
    SEGMENT_SECONDS,
    Forest,
    grow_all,
)
from app.navigation.clips import segment_clip
from app.navigation.scene import DOORS, HALL_LENGTH, HALL_WIDTH
from app.navigation.simulate import FEATURE_NAMES, simulate_segments
from app.worlds.dbfile import FILE_FORMAT, content_checksum, read_database, write_database

WORLD = "navigation"
FILE_VERSION = 1
MIN_OPTION_DISTANCE = 0.5
MAX_REDRAW_ROUNDS = 100
_ARRAYS = ("family", "robot_initial", "ped_initial", "ped_params", "ped_kind", "manoeuvre")
_ARRAYS += ("robot_params", "raw_features", "feature_mean", "feature_std")


class NavigationDatabaseError(ValueError):
    """A navigation query database file cannot be read or fails its checksum."""


@dataclass
class TreeStates:
    """All states of one query: robot (nodes, T+1, 4), peds (nodes, P, T+1, 5), controls
    (nodes, T, 2); or of m queries, with a leading m."""

    robot: np.ndarray
    peds: np.ndarray
    controls: np.ndarray


@dataclass(frozen=True, eq=False)
class NavigationDatabase:
    """N hierarchical navigation queries (module docstring); conforms to
    ``app.worlds.base.QueryDb``.

    Attributes:
        family: (N,) int8 index into ``pedestrians.FAMILIES``.
        robot_initial: (N, 4); ped_initial: (N, P, 5); ped_params: (N, P, 6);
            ped_kind: (N, P) int8 index into ``pedestrians.BEHAVIOURS``.
        manoeuvre: (N, nodes) int8 index into ``robot.MANOEUVRES``;
            robot_params: (N, nodes, 4) float32 (``robot.PARAMS``).
        raw_features: (N, nodes, d); feature_mean, feature_std: (d,).
    """

    family: np.ndarray
    robot_initial: np.ndarray
    ped_initial: np.ndarray
    ped_params: np.ndarray
    ped_kind: np.ndarray
    manoeuvre: np.ndarray
    robot_params: np.ndarray
    raw_features: np.ndarray
    feature_mean: np.ndarray
    feature_std: np.ndarray
    subqueries: int
    seed: int
    min_option_distance: float = MIN_OPTION_DISTANCE
    feature_names: tuple[str, ...] = FEATURE_NAMES
    world: ClassVar[str] = WORLD
    """The world's name (``app.worlds``), also in the file's metadata."""
    features: np.ndarray = field(init=False, repr=False)
    checksum: str = field(init=False)

    def __post_init__(self) -> None:
        scaled = scale_features(self.raw_features, self.feature_mean, self.feature_std)
        object.__setattr__(self, "features", scaled)
        object.__setattr__(self, "checksum", content_checksum(self._arrays(), self._metadata()))

    def __len__(self) -> int:
        return len(self.family)

    @property
    def n_nodes(self) -> int:
        """Segments per query, 2^(s+1) − 1."""
        return n_nodes(self.subqueries)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in _ARRAYS}

    def _metadata(self) -> dict:
        return {
            "format": FILE_FORMAT,
            "world": WORLD,
            "version": FILE_VERSION,
            "subqueries": int(self.subqueries),
            "seed": int(self.seed),
            "min_option_distance": float(self.min_option_distance),
            "feature_names": list(self.feature_names),
            "families": list(pd.FAMILIES),
            "behaviours": list(pd.BEHAVIOURS),
            "manoeuvres": list(rb.MANOEUVRES),
            "robot_params": list(rb.PARAMS),
            "ped_params": list(pd.PARAMS),
            "dt": rb.DT,
            "steps": rb.STEPS,
            "robot_clearance": ROBOT_CLEARANCE,
            "ped_clearance": PED_CLEARANCE,
            "hall": [HALL_LENGTH, HALL_WIDTH, list(DOORS)],
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the database atomically (``app.worlds.dbfile``)."""
        write_database(path, self._arrays(), self._metadata(), self.checksum)

    @classmethod
    def load(cls, path: str | os.PathLike) -> NavigationDatabase:
        """Read a file written by ``save``; ``NavigationDatabaseError`` naming the file if it is
        unreadable, of another world or version, or fails its checksum."""
        rebuild = "rebuild it with `rdyn build-queries --world navigation`"
        arrays, meta = read_database(path, world=WORLD, version=FILE_VERSION, names=_ARRAYS,
                                     error=NavigationDatabaseError, rebuild=rebuild)  # fmt: skip
        db = cls(**arrays, subqueries=meta["subqueries"], seed=meta["seed"],
                 min_option_distance=meta["min_option_distance"],
                 feature_names=tuple(meta["feature_names"]))  # fmt: skip
        if db._metadata() != meta:
            raise NavigationDatabaseError(
                f"{path}: built for other navigation-world constants than this code"
            )
        return db

    def tree_states(self, query_index: int) -> TreeStates:
        """Re-simulate one query from its stored parameters (``trees_states`` of one row)."""
        q = self._check_query(query_index)
        tree = self.trees_states(slice(q, q + 1))
        return TreeStates(tree.robot[0], tree.peds[0], tree.controls[0])

    def trees_states(self, rows: slice | np.ndarray) -> TreeStates:
        """Re-simulate queries ``rows`` level by level: robot (m, nodes, T+1, 4), peds
        (m, nodes, P, T+1, 5), controls (m, nodes, T, 2)."""
        r_init, p_init = self.robot_initial[rows], self.ped_initial[rows]
        behaviour, params = self.ped_params[rows], self.robot_params[rows]
        m, nodes, p = len(r_init), self.n_nodes, p_init.shape[1]
        robot = np.empty((m, nodes, rb.STEPS + 1, 4))
        peds = np.empty((m, nodes, p, rb.STEPS + 1, pd.STATE_COLUMNS))
        ctrl = np.empty((m, nodes, rb.STEPS, 2))
        for lvl in range(self.subqueries + 1):
            idx = np.array(level_nodes(lvl))
            k = len(idx)
            if lvl == 0:
                r0, p0 = r_init[:, None], p_init[:, None]
            else:
                r0, p0 = robot[:, (idx - 1) // 2, -1], peds[:, (idx - 1) // 2][:, :, :, -1]
            out = simulate_segments(
                r0.reshape(m * k, 4), params[:, idx].reshape(m * k, -1),
                p0.reshape(m * k, p, -1), np.repeat(behaviour, k, axis=0),
                np.full(m * k, lvl * SEGMENT_SECONDS),
            )  # fmt: skip
            robot[:, idx] = out[0].reshape(m, k, *out[0].shape[1:])
            peds[:, idx] = out[1].reshape(m, k, *out[1].shape[1:])
            ctrl[:, idx] = out[2].reshape(m, k, *out[2].shape[1:])
        return TreeStates(robot, peds, ctrl)

    def clip(self, query_index: int, node: int) -> dict:
        """The ``rdyn-topdown/1`` clip of one node of one query."""
        self._check_node(node)
        return self._clip(query_index, node, self.tree_states(query_index))

    def query_clips(self, query_index: int) -> list[dict]:
        """The clips of all nodes of one query, in heap order (one re-simulation)."""
        tree = self.tree_states(query_index)
        return [self._clip(query_index, n, tree) for n in range(self.n_nodes)]

    def _clip(self, q: int, node: int, tree: TreeStates) -> dict:
        extra = {
            "query": int(q),
            "node": int(node),
            "label": node_label(node),
            "manoeuvre": rb.MANOEUVRES[int(self.manoeuvre[q, node])],
            "scenario": pd.FAMILIES[int(self.family[q])],
        }
        return segment_clip(
            tree.robot[node],
            tree.peds[node],
            self.raw_features[q, node],
            self.features[q, node],
            feature_names=self.feature_names,
            t0=level(node) * SEGMENT_SECONDS,
            extra=extra,
        )

    def _check_query(self, query_index: int) -> int:
        if not 0 <= int(query_index) < len(self):
            raise IndexError(f"query index {query_index} out of range [0, {len(self)})")
        return int(query_index)

    def _check_node(self, node: int) -> None:
        if not 0 <= int(node) < self.n_nodes:
            raise IndexError(f"node {node} out of range [0, {self.n_nodes})")


def build_navigation_database(
    n: int,
    subqueries: int = 2,
    seed: int = 0,
    *,
    min_option_distance: float = MIN_OPTION_DISTANCE,
    progress: Callable[[str], None] | None = None,
) -> NavigationDatabase:
    """Build n navigation queries with s = ``subqueries`` (deterministic for ``seed``)."""
    if n < 1 or subqueries < 1:
        raise ValueError("need n >= 1 queries and subqueries >= 1")
    if not min_option_distance >= 0:
        raise ValueError("min_option_distance must be >= 0")
    say = progress or (lambda _msg: None)
    rng = np.random.default_rng(seed)
    forest = Forest.empty(pd.sample_scenarios(n, rng), subqueries)
    say(f"simulating {n} queries x {n_nodes(subqueries)} segments")
    grow_all(forest, np.ones(forest.manoeuvre.shape, dtype=bool), rng, say)
    _redraw_near_duplicates(forest, rng, min_option_distance, say)
    mean, std = feature_scaling(forest.raw)
    s = forest.scen
    return NavigationDatabase(
        s["family"], s["robot0"], s["peds0"], s["ped_params"], s["ped_kind"],
        forest.manoeuvre, forest.robot_params, forest.raw, mean, std,
        subqueries, seed, float(min_option_distance),
    )  # fmt: skip


def _redraw_near_duplicates(forest: Forest, rng, threshold: float, say) -> None:
    """Redraw near-duplicate option pairs and their subtrees until none remains under the
    final scaling (as ``app.driving.querydb`` does)."""
    below = descendants(forest.subqueries)
    for round_ in range(1, MAX_REDRAW_ROUNDS + 1):
        _, std = feature_scaling(forest.raw)
        bad = near_duplicate_pairs(forest.raw, std, threshold)
        if not bad.any():
            return
        say(f"redraw round {round_}: {int(bad.sum())} near-duplicate sub-queries")
        parents = np.arange(bad.shape[1])
        mask = (bad[:, :, None] & (below[2 * parents + 1] | below[2 * parents + 2])).any(axis=1)
        grow_all(forest, mask, rng, say)
    raise RuntimeError(f"near-duplicates remain after {MAX_REDRAW_ROUNDS} redraw rounds")
