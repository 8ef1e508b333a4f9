"""Rating items for worlds without a planner: continuations taken from the query database.

Driving plans a new continuation of a demo for each validation weight vector
(``app.driving.rating``). A world without a planner (navigation, imported) has only the clips
in its database, so :func:`plan_from_database` does this instead: it picks a demo query from
``allowed`` with ``rng``, draws the item's weight vectors with the driving planner's design
(``app.driving.rating.design`` with ``held=()``: ŵ_j and its perturbation for each shown
mode, and one random vector, every component perturbed), and
for each vector takes, among the database's continuations of that demo's first clip (node 0),
the one that scores best. A continuation is a path from a child of node 0 down to a leaf
(nodes 1 | 2, then one child per level: 2^s of them), scored by w · φ summed over its nodes
(the scaled features ``db.features``), ties going to the first in heap order. Each plan's
``clip()`` is that continuation as one clip starting where the demo ends: its nodes' clips
joined (top-down: the agents' states one after another; image sequences: the frames; videos:
``segments``, played one after another by ``media.js``).

With 2^s continuations and 2k + 1 vectors, two vectors may take the same continuation; the
record lists such pairs (``duplicates``) and ``passed`` is False then, as in driving's record.
``restarts`` is accepted for the common signature and unused (nothing is optimised).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np

from app.driving import rating
from app.driving.features import FEATURE_NAMES
from app.driving.tree import node_label
from app.worlds.base import MEDIA_FORMAT, TOPDOWN_FORMAT, QueryDb

SOURCE = "database"
_APP_KEYS = ("query", "node", "label", "id")


def continuations(subqueries: int) -> list[tuple[int, ...]]:
    """Every path below node 0 to a leaf, in heap order: [(1, 3), (1, 4), (2, 5), (2, 6)] for
    s = 2 (each node n's options are 2n + 1 and 2n + 2)."""
    paths = []
    for sides in product((1, 2), repeat=subqueries):
        node, path = 0, []
        for side in sides:
            node = 2 * node + side
            path.append(node)
        paths.append(tuple(path))
    return sorted(paths)


def continuation_scores(
    features: np.ndarray, w: np.ndarray, paths: list[tuple[int, ...]]
) -> np.ndarray:
    """(len(paths),) w · Σ φ over each path's nodes; features (nodes, d) of one query."""
    return np.array([float(np.sum(features[list(p)] @ np.asarray(w, dtype=float))) for p in paths])


def design(
    w_hats: Sequence[np.ndarray],
    rng: np.random.Generator,
    modes: Sequence[int] | None,
    feature_names: Sequence[str],
) -> dict[str, np.ndarray]:
    """The item's weight vectors by name: ``app.driving.rating.design``, draw for draw, with
    no component held (``held=()``): driving's held components are its road-boundary and
    proximity features, and a database's continuations need no such guard (they are what the
    database has). A database with driving's feature names holds driving's (its design
    exactly)."""
    held = rating.HELD if tuple(feature_names) == FEATURE_NAMES else ()
    return rating.design(w_hats, rng, modes=modes, held=held)[0]


@dataclass
class DatabaseContinuation:
    """One rating clip from the database: the nodes of query ``db_query`` it joins, and its
    score w · Σ φ."""

    db: QueryDb
    db_query: int
    nodes: tuple[int, ...]
    score: float

    def clip(self) -> dict:
        """The continuation as one clip starting where the demo ends (module docstring)."""
        parts = [self.db.clip(self.db_query, n) for n in self.nodes]
        demo = self.db.clip(self.db_query, 0)
        clip = join_clips(parts)
        clip["t0"] = round(float(demo["t0"]) + float(demo["steps"]) * float(demo["dt"]), 9)
        return clip


@dataclass
class DatabaseRatingPlan:
    """A rating item from the database (``app.worlds.base.RatingPlan``)."""

    db_query: int
    weights: dict[str, np.ndarray]
    plans: dict[str, DatabaseContinuation]
    record: dict


def plan_from_database(
    db: QueryDb,
    w_hats: Sequence[np.ndarray],
    rng: np.random.Generator,
    *,
    allowed: np.ndarray,
    modes: Sequence[int] | None = None,
    restarts: int = 2,
) -> DatabaseRatingPlan:
    """A rating item whose continuations are the database's best for each vector (module
    docstring): the demo ``rng.choice(allowed)`` (any query of the database when ``allowed``
    is empty: a small database whose every query was asked), then the design's vectors.

    Returns the plan with ``record``: ``source`` "database", per name the nodes, labels and
    score of its continuation, ``duplicates`` (pairs of names sharing one), ``passed`` (no
    pair shares one), ``demo_reused`` (the demo was drawn from every query) and ``attempts``
    (one, like driving's record, for the exports)."""
    del restarts  # nothing is optimised
    allowed = np.asarray(allowed)
    reused = allowed.size == 0  # a small database whose every query was asked
    q = int(rng.choice(np.arange(len(db)) if reused else allowed))
    weights = design(w_hats, rng, modes, db.feature_names)
    paths = continuations(db.subqueries)
    plans, chosen = {}, {}
    for name, w in weights.items():
        scores = continuation_scores(db.features[q], w, paths)
        best = int(np.argmax(scores))
        plans[name] = DatabaseContinuation(db, q, paths[best], float(scores[best]))
        chosen[name] = {
            "nodes": list(paths[best]),
            "labels": [node_label(n) for n in paths[best]],
            "score": round(float(scores[best]), 6),
        }
    names = list(plans)
    duplicates = [
        [a, b]
        for i, a in enumerate(names)
        for b in names[i + 1 :]
        if plans[a].nodes == plans[b].nodes
    ]
    record = {
        "source": SOURCE,
        "passed": not duplicates,
        "demo_reused": reused,
        "continuations": chosen,
        "duplicates": duplicates,
        "attempts": [{"db_query": q, "redrawn": {}, "duplicates": duplicates}],
    }
    return DatabaseRatingPlan(q, weights, plans, record)


def join_clips(parts: list[dict]) -> dict:
    """One clip of consecutive clips of one format: top-down agents' states one after another
    (the first row of each later part, its start, dropped), image frames one after another,
    videos as ``segments``; the app's keys (query, node, label, id) and features removed. A
    top-down path whose parts differ in dt or agents is shown as its first part alone."""
    clean = [{k: v for k, v in p.items() if k not in _APP_KEYS and k != "features"} for p in parts]
    first = dict(clean[0])
    if len(clean) == 1:
        return first
    if first["format"] == TOPDOWN_FORMAT:
        ids = [a["id"] for a in first["agents"]]
        if any(p["dt"] != first["dt"] or [a["id"] for a in p["agents"]] != ids for p in clean):
            return first
        for i, agent in enumerate(first["agents"]):
            states = list(agent["states"])
            for p in clean[1:]:
                states.extend(p["agents"][i]["states"][1:])
            first["agents"][i] = {**agent, "states": states}
        first["steps"] = sum(int(p["steps"]) for p in clean)
        return first
    if first["format"] == MEDIA_FORMAT:
        seconds = sum(float(p["steps"]) * float(p["dt"]) for p in clean)
        if all(p["kind"] == "images" and p["fps"] == first["fps"] for p in clean):
            first["frames"] = [f for p in clean for f in p["frames"]]
            first["steps"] = len(first["frames"])
            return first
        first["segments"] = clean
        first["steps"] = max(1, round(seconds / float(first["dt"])))
        return first
    return first
