"""The hierarchical query database: random queries, their features, storage and clips.

A query is a tree of 2^(s+1) − 1 ego segments in heap order (``app.driving.tree``): node 0 is
the q0 demonstration and nodes 2p + 1 / 2p + 2 are options A / B continuing node p. The
environment car (``app.driving.scenarios``) runs through all of them, continuous in state.

Features are stored raw and scaled: standardised per feature over every trajectory in the
database, φ_scaled = (φ_raw − mean) / std, with mean and std stored. A sub-query whose two
options lie closer than ``min_option_distance`` in scaled feature space (Euclidean norm of
the scaled difference, ``option_distance``) is a near-duplicate: its two options are redrawn
(from the same start state) and the query re-simulated, until no pair in the database is below
the threshold under the database's final scaling.

The file (``save``/``load``) is an .npz of the parameters that re-create every clip exactly
(initial states, float32 controls, environment-car family and parameters), the raw features,
the scaling, a JSON metadata string and a SHA-256 checksum over all of it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from app.driving.builder import Forest, descendants, grow
from app.driving.clips import segment_clip
from app.driving.dynamics import DT, INTERVALS, LANE_WIDTH, STEPS
from app.driving.features import FEATURE_NAMES, feature_scaling, scale_features
from app.driving.sampling import DRIFT_FRACTION, MANOEUVRES
from app.driving.scenarios import FAMILIES, PARAM_NAMES, Scenarios, draw_scenarios, sample_scenarios
from app.driving.tree import TreeResult, level, n_nodes, node_label, simulate_tree
from app.worlds.dbfile import FILE_FORMAT, content_checksum, read_database, write_database

FILE_VERSION = 2
"""Version 2 (issue 10): behaviour-based segments with a manoeuvre label per node."""
LEGACY_CLEARANCE = 0.01
"""The footprint gap of databases built before ``min_clearance`` was a setting."""
QUERY_CLEARANCE = 0.03
"""The footprint gap (road units) the two cars keep in every segment of a new database. With
the legacy 0.01, 2.9 % of the default database's segments and 14 % of its queries came closer
than 0.03, which looks like touching on screen (issue 27); 0.03 builds as fast and leaves none.
``rdyn build-queries --min-clearance 0.01`` rebuilds a legacy database."""
MIN_OPTION_DISTANCE = 0.5
"""Default near-duplicate threshold (scaled feature units)."""
MAX_REDRAW_ROUNDS = 100
_ARRAYS = ("family", "scenario_params", "ego_initial", "env_initial", "controls", "manoeuvre")
_ARRAYS += ("raw_features", "feature_mean", "feature_std")


class QueryDatabaseError(ValueError):
    """A query database file cannot be read or fails its checksum."""


def option_distance(raw_a: np.ndarray, raw_b: np.ndarray, std: np.ndarray) -> np.ndarray:
    """‖(φ_A − φ_B) / std‖₂, the distance of two options in scaled feature space.

    Args:
        raw_a, raw_b: (..., d) raw features; std: (d,) feature standard deviations.

    Returns:
        (...,) distances.
    """
    return np.linalg.norm((np.asarray(raw_a) - np.asarray(raw_b)) / std, axis=-1)


def near_duplicate_pairs(raw: np.ndarray, std: np.ndarray, threshold: float) -> np.ndarray:
    """Which sub-queries of each query are near-duplicates.

    Args:
        raw: (n, 2^(s+1) − 1, d) raw features in heap order; std: (d,) scaling.
        threshold: minimum allowed ``option_distance``.

    Returns:
        (n, 2^s − 1) bool; entry [q, p] is True when the options 2p + 1 and 2p + 2 that
        continue node p of query q are closer than ``threshold``.
    """
    parents = np.arange((np.shape(raw)[1] - 1) // 2)
    return option_distance(raw[:, 2 * parents + 1], raw[:, 2 * parents + 2], std) < threshold


@dataclass(frozen=True, eq=False)
class QueryDatabase:
    """A database of N hierarchical queries (see the module docstring).

    Attributes:
        family: (N,) int8 environment-car family index into ``FAMILIES``.
        scenario_params: (N, 4) environment-car parameters (``PARAM_NAMES``).
        ego_initial, env_initial: (N, 4) initial states (x, y, θ, v).
        controls: (N, nodes, INTERVALS, 2) float32 ego controls in heap order.
        manoeuvre: (N, nodes) int8 ego manoeuvre of each node, index into ``MANOEUVRES``.
        raw_features: (N, nodes, d) raw features; feature_mean, feature_std: (d,) scaling.
        subqueries, seed, min_option_distance, drift_fraction, min_clearance: build settings
            (``min_clearance``: the footprint gap between the cars every segment keeps;
            files built before it was a setting have 0.01, and a database built with 0.01
            has their metadata and checksum).
    """

    family: np.ndarray
    scenario_params: np.ndarray
    ego_initial: np.ndarray
    env_initial: np.ndarray
    controls: np.ndarray
    manoeuvre: np.ndarray
    raw_features: np.ndarray
    feature_mean: np.ndarray
    feature_std: np.ndarray
    subqueries: int
    seed: int
    min_option_distance: float
    drift_fraction: float
    min_clearance: float = LEGACY_CLEARANCE
    feature_names: tuple[str, ...] = FEATURE_NAMES
    features: np.ndarray = field(init=False, repr=False)
    checksum: str = field(init=False)
    world: ClassVar[str] = "driving"
    """The world's name (``app.worlds``); a class constant, in neither metadata nor checksum."""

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

    @property
    def scenario_families(self) -> np.ndarray:
        """(N,) family name of each query's environment car."""
        return np.array(FAMILIES)[self.family]

    @property
    def scenarios(self) -> Scenarios:
        """The queries' scenarios (families, parameters, initial states)."""
        return Scenarios(self.family, self.scenario_params, self.ego_initial, self.env_initial)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in _ARRAYS}

    def _clearance_metadata(self) -> dict:
        """``min_clearance`` in the metadata unless it is the legacy 0.01 (so those files,
        and databases rebuilt with 0.01, keep their checksum)."""
        if float(self.min_clearance) == LEGACY_CLEARANCE:
            return {}
        return {"min_clearance": float(self.min_clearance)}

    def _metadata(self) -> dict:
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "subqueries": int(self.subqueries),
            "seed": int(self.seed),
            "min_option_distance": float(self.min_option_distance),
            "drift_fraction": float(self.drift_fraction),
            **self._clearance_metadata(),
            "manoeuvres": list(MANOEUVRES),
            "feature_names": list(self.feature_names),
            "families": list(FAMILIES),
            "param_names": list(PARAM_NAMES),
            "dt": DT,
            "steps": STEPS,
            "intervals": INTERVALS,
            "lane_width": LANE_WIDTH,
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the database to an .npz file (compressed, atomically) with its metadata and
        checksum (``app.worlds.dbfile``)."""
        write_database(path, self._arrays(), self._metadata(), self.checksum)

    @classmethod
    def load(cls, path: str | os.PathLike) -> QueryDatabase:
        """Read a database written by ``save``; raise ``QueryDatabaseError`` if it is unreadable,
        of another format, or its content does not match its stored checksum."""
        arrays, meta = read_database(path, world="driving", version=FILE_VERSION, names=_ARRAYS,
                                     error=QueryDatabaseError,
                                     rebuild="rebuild it with `rdyn build-queries`")  # fmt: skip
        keys = ("subqueries", "seed", "min_option_distance", "drift_fraction")
        db = cls(**arrays, **{k: meta[k] for k in keys}, feature_names=tuple(meta["feature_names"]),
                 min_clearance=meta.get("min_clearance", LEGACY_CLEARANCE))  # fmt: skip
        if db._metadata() != meta:
            raise QueryDatabaseError(
                f"{path}: built for other driving-world constants or features than this code"
            )
        return db

    def tree_states(self, query_index: int) -> TreeResult:
        """Re-simulate one query from its stored parameters, keeping all states.

        Returns a ``TreeResult`` with m = 1: ``ego_states``/``env_states`` (1, nodes, STEPS + 1, 4).
        """
        q = self._check_query(query_index)
        controls = self.controls[q : q + 1].astype(np.float64)
        return simulate_tree(
            self.scenarios.take(slice(q, q + 1)), controls, self.subqueries, keep_states=True
        )

    def segment_states(self, query_index: int, node: int) -> tuple[np.ndarray, np.ndarray]:
        """(ego, env) states, each (STEPS + 1, 4), of one node of one query."""
        self._check_node(node)
        tree = self.tree_states(query_index)
        return tree.ego_states[0, node], tree.env_states[0, node]

    def clip(self, query_index: int, node: int) -> dict:
        """The JSON-able clip (``app.driving.clips``) of one node of one query."""
        ego, env = self.segment_states(query_index, node)
        return self._clip(query_index, node, ego, env)

    def query_clips(self, query_index: int) -> list[dict]:
        """The clips of all nodes of one query, in heap order (one re-simulation)."""
        tree = self.tree_states(query_index)
        return [
            self._clip(query_index, n, tree.ego_states[0, n], tree.env_states[0, n])
            for n in range(self.n_nodes)
        ]

    def _clip(self, q: int, node: int, ego: np.ndarray, env: np.ndarray) -> dict:
        extra = {
            "query": int(q),
            "node": int(node),
            "label": node_label(node),
            "manoeuvre": MANOEUVRES[int(self.manoeuvre[q, node])],
        }
        return segment_clip(
            ego,
            env,
            self.raw_features[q, node],
            self.features[q, node],
            feature_names=self.feature_names,
            scenario=FAMILIES[int(self.family[q])],
            t0=level(node) * STEPS * DT,
            extra=extra,
        )

    def _check_query(self, query_index: int) -> int:
        if not 0 <= int(query_index) < len(self):
            raise IndexError(f"query index {query_index} out of range [0, {len(self)})")
        return int(query_index)

    def _check_node(self, node: int) -> None:
        if not 0 <= int(node) < self.n_nodes:
            raise IndexError(f"node {node} out of range [0, {self.n_nodes})")


def build_query_database(
    n: int,
    subqueries: int = 2,
    seed: int = 0,
    *,
    min_option_distance: float = MIN_OPTION_DISTANCE,
    drift_fraction: float = DRIFT_FRACTION,
    min_clearance: float = QUERY_CLEARANCE,
    progress: Callable[[str], None] | None = None,
) -> QueryDatabase:
    """Build n hierarchical queries with s = ``subqueries`` (deterministic for ``seed``).

    Scenarios come from ``sample_scenarios`` (families balanced, close starts redrawn), ego
    segments from the manoeuvre library (``app.driving.sampling``), each checked by
    ``builder.acceptable`` and redrawn until it passes; a query with a node that cannot be
    filled gets a new scenario. Near-duplicate sub-queries are then redrawn, with everything
    below them (module docstring). ``progress`` receives human-readable status lines.
    """
    if n < 1 or subqueries < 1:
        raise ValueError("need n >= 1 queries and subqueries >= 1")
    say = progress or (lambda _msg: None)
    rng = np.random.default_rng(seed)
    if not 0 <= min_clearance < 1:
        raise ValueError("min_clearance must be in [0, 1) road units")
    forest = Forest.empty(sample_scenarios(n, rng), subqueries)
    forest.min_clearance = float(min_clearance)
    say(f"simulating {n} queries x {n_nodes(subqueries)} segments")
    _grow_all(forest, np.ones(forest.manoeuvre.shape, dtype=bool), rng, drift_fraction, say)
    _redraw_near_duplicates(forest, rng, min_option_distance, drift_fraction, say)
    mean, std = feature_scaling(forest.raw)
    scen = forest.scen
    return QueryDatabase(
        scen.family.astype(np.int8),
        scen.params,
        scen.ego0,
        scen.env0,
        forest.controls.astype(np.float32),
        forest.manoeuvre.astype(np.int8),
        forest.raw,
        mean,
        std,
        subqueries,
        seed,
        min_option_distance,
        drift_fraction,
        min_clearance=float(min_clearance),
    )


def _grow_all(forest: Forest, mask: np.ndarray, rng, drift: float, say) -> None:
    """``grow`` the masked nodes; give failed queries new scenarios and regrow them whole."""
    failed = grow(forest, mask, rng, drift)
    for round_ in range(1, MAX_REDRAW_ROUNDS + 1):
        if not failed.any():
            return
        rows = np.flatnonzero(failed)
        say(f"new scenario round {round_}: {rows.size} queries")
        redo = draw_scenarios(forest.scen.family[rows], rng)
        for name in ("params", "ego0", "env0"):
            getattr(forest.scen, name)[rows] = getattr(redo, name)
        whole = np.zeros(mask.shape, dtype=bool)
        whole[rows] = True
        failed = grow(forest, whole, rng, drift)
    raise RuntimeError(f"queries still unfilled after {MAX_REDRAW_ROUNDS} rounds")


def _redraw_near_duplicates(forest: Forest, rng, threshold: float, drift: float, say) -> None:
    """Redraw near-duplicate option pairs and their subtrees until none remains under the
    final scaling."""
    below = descendants(forest.subqueries)
    for round_ in range(1, MAX_REDRAW_ROUNDS + 1):
        _, std = feature_scaling(forest.raw)
        bad = near_duplicate_pairs(forest.raw, std, threshold)
        if not bad.any():
            return
        say(f"redraw round {round_}: {int(bad.sum())} near-duplicate sub-queries")
        parents = np.arange(bad.shape[1])
        mask = (bad[:, :, None] & (below[2 * parents + 1] | below[2 * parents + 2])).any(axis=1)
        _grow_all(forest, mask, rng, drift, say)
    raise RuntimeError(f"near-duplicates remain after {MAX_REDRAW_ROUNDS} redraw rounds")
