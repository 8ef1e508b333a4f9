"""A tiny world for the tests of the world interface (issue 30): a real implementation of
``app.worlds.base.World`` whose databases are .npz files of random features, a dot moving
right in a ``rdyn-topdown/1`` clip per node. Registered by the tests under the name "toy"."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NAME = "toy"
FEATURES = ("progress", "comfort", "politeness")


@dataclass(frozen=True, eq=False)
class ToyDatabase:
    raw_features: np.ndarray
    subqueries: int
    world: str = NAME
    feature_names: tuple[str, ...] = FEATURES
    features: np.ndarray = field(init=False, repr=False)
    checksum: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "features", self.raw_features)
        digest = hashlib.sha256(self.raw_features.tobytes()).hexdigest()
        object.__setattr__(self, "checksum", digest)

    def __len__(self) -> int:
        return len(self.raw_features)

    @property
    def n_nodes(self) -> int:
        return 2 ** (self.subqueries + 1) - 1

    def clip(self, query_index: int, node: int) -> dict:
        states = [[0.1 * t, float(node), 0.0] for t in range(11)]
        feats = self.features[query_index, node]
        return {
            "format": "rdyn-topdown/1",
            "dt": 0.2,
            "steps": 10,
            "t0": 0.0,
            "bounds": [0, -1, 1, 8],
            "scene": {"polygons": [], "lines": []},
            "agents": [
                {
                    "id": "ego",
                    "role": "ego",
                    "shape": {"kind": "circle", "radius": 0.1},
                    "states": states,
                }
            ],  # fmt: skip
            "features": {"names": list(FEATURES), "raw": feats.tolist(), "scaled": feats.tolist()},
            "query": int(query_index),
            "node": int(node),
            "label": f"node {node}",
        }

    def query_clips(self, query_index: int) -> list[dict]:
        return [self.clip(query_index, n) for n in range(self.n_nodes)]


def save_toy_database(path: Path, n: int = 20, subqueries: int = 2, seed: int = 0) -> Path:
    """Write a toy database of ``n`` queries to ``path``."""
    rng = np.random.default_rng(seed)
    raw = rng.normal(size=(n, 2 ** (subqueries + 1) - 1, len(FEATURES)))
    meta = json.dumps({"world": NAME, "subqueries": subqueries})
    np.savez(path, raw_features=raw, metadata=np.array(meta))
    return path


class ToyWorld:
    name = NAME
    title = "Toy dots"
    description = "A dot moving right; random features (tests only)."
    renderer = "topdown"
    text = {"agent": "the dot", "task": "Which dot would you rather be?", "instructions": "Dots."}
    attention_checks = False

    def load(self, path: str) -> ToyDatabase:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["metadata"]))
            return ToyDatabase(np.asarray(data["raw_features"]), int(meta["subqueries"]))

    def plan_rating_item(self, db, w_hats: Sequence[np.ndarray], rng, *, allowed,  # noqa: ANN001
                         modes=None, restarts=2):  # noqa: ANN001, ANN201, ARG002 # fmt: skip
        raise NotImplementedError("the toy world plans no rating items")


WORLD = ToyWorld()
