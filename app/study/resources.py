"""Process-wide numerical resources: query databases, selectors and clips, built once."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.acquisition import QuerySelector, Selection
from app.core.model import ModelSpec, transition_prior
from app.driving.querydb import QueryDatabase
from app.study.errors import NotFoundError
from app.study.studies import StudyConfig


def model_spec(config: StudyConfig) -> ModelSpec:
    """The ModelSpec of a study (d = 5 driving features)."""
    G = transition_prior(config.transition_prior, config.modes)
    return ModelSpec.create(config.modes, 5, config.subqueries, G)


@dataclass
class LockedSelector:
    """A QuerySelector with a lock: its kernel's buffers and workers are not thread-safe."""

    selector: QuerySelector
    lock: threading.Lock = field(default_factory=threading.Lock)

    def select(self, theta: np.ndarray, weights: np.ndarray, *, exclude: list[int], rng):  # noqa: ANN001
        """Select the best query not excluded (see QuerySelector.select)."""
        with self.lock:
            return self.selector.select(theta, weights, exclude=exclude, rng=rng)


class Resources:
    """Query databases and selectors per (path, acquisition), and an LRU cache of clips."""

    def __init__(self, *, selection_workers: int = 1, clip_cache: int = 4096) -> None:
        self.selection_workers = selection_workers
        self._dbs: dict[str, QueryDatabase] = {}
        self._selectors: dict[tuple, LockedSelector] = {}
        self._clips: OrderedDict[tuple, dict] = OrderedDict()
        self._clip_cache = clip_cache
        self._lock = threading.Lock()

    def query_db(self, config: StudyConfig) -> QueryDatabase:
        """The study's query database, loaded once and checked against the stored checksum."""
        key = str(Path(config.query_db).resolve())
        with self._lock:
            if key not in self._dbs:
                if not Path(key).exists():
                    raise NotFoundError(f"query database {config.query_db} is missing")
                self._dbs[key] = QueryDatabase.load(key)
            db = self._dbs[key]
        if config.query_db_checksum and db.checksum != config.query_db_checksum:
            raise NotFoundError(f"query database {config.query_db} differs from the study's")
        return db

    def selector(self, config: StudyConfig) -> LockedSelector:
        """The selector of the study's database and acquisition, built once per process."""
        db = self.query_db(config)
        spec = model_spec(config)
        key = (db.checksum, config.acquisition, spec.modes, spec.subqueries, spec.G.tobytes())
        with self._lock:
            if key not in self._selectors:
                sel = QuerySelector(
                    db.features, spec, config.acquisition, workers=self.selection_workers
                )
                self._selectors[key] = LockedSelector(sel)
            return self._selectors[key]

    def select(self, config: StudyConfig, theta, weights, *, exclude, rng) -> Selection:  # noqa: ANN001
        """Select the next query for a study."""
        return self.selector(config).select(theta, weights, exclude=exclude, rng=rng)

    def warm_up(self, config: StudyConfig) -> None:
        """Build the study's selector and run one selection, so worker processes are started."""
        spec = model_spec(config)
        theta = np.zeros((config.samples, spec.n_params))
        self.select(config, theta, None, exclude=[], rng=np.random.default_rng(0))

    def clip(self, config: StudyConfig, db_query: int, node: int) -> dict:
        """The JSON clip of one node of a database query, with its id ``"{query}:{node}"``."""
        db = self.query_db(config)
        key = (db.checksum, db_query, node)
        with self._lock:
            if key in self._clips:
                self._clips.move_to_end(key)
                return self._clips[key]
        clip = {"id": f"{db_query}:{node}", **db.clip(db_query, node)}
        with self._lock:
            self._clips[key] = clip
            while len(self._clips) > self._clip_cache:
                self._clips.popitem(last=False)
        return clip

    def close(self) -> None:
        """Stop selector worker processes."""
        with self._lock:
            for sel in self._selectors.values():
                sel.selector.close()
            self._selectors.clear()
