"""A process's learning runtime: query databases, selectors, clips, the learning and planner
processes (``learning.workers``), the participants' per-process locks and, when planning ahead,
the background planner: built once per process (``create_app`` builds one). Caches and pools
only: policies (where a study's query database may live) are passed in at construction."""

from __future__ import annotations

import os
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from app.core.acquisition import QuerySelector
from app.core.pair_kernel import warm_up as warm_selection_kernel
from app.core.parallel import exit_with_parent
from app.study.config import StudyConfig
from app.study.errors import NotFoundError
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.learning.inflight import InFlight
from app.study.learning.selection import LockedSelector
from app.study.learning.workers import ProcessSlots, job_key, learning_worker_setup, one_blas_thread
from app.worlds.base import QueryDb
from app.worlds.registry import load_query_database, world_of_database
from app.worlds.registry import warm_up as warm_world


@dataclass(frozen=True)
class QueryDbPolicy:
    """Where a study's query database may live (None: anywhere) and its largest size."""

    dirs: tuple[Path, ...] | None = None
    max_bytes: int | None = None


ANYWHERE = QueryDbPolicy()
Hold = Callable[[str], AbstractContextManager[None]]


class ParticipantLocks:
    """One lock per participant, so one participant's actions and updates run one at a time."""

    def __init__(self) -> None:
        self._locks: weakref.WeakValueDictionary[str, threading.Lock] = (
            weakref.WeakValueDictionary()
        )
        self._guard = threading.Lock()

    @contextmanager
    def hold(self, participant_id: str) -> Iterator[None]:
        """Hold the participant's lock for the duration of the block."""
        with self._guard:
            lock = self._locks.get(participant_id)
            if lock is None:
                lock = threading.Lock()
                self._locks[participant_id] = lock
        with lock:
            yield


class Background(Protocol):
    """A planner of rating items ahead (``app.study.session.background.BackgroundPlanner``)."""

    def schedule(self, participant_id: str, *, urgent: bool) -> None:
        """Plan whatever rating item of the participant is due (``urgent``: they wait)."""

    def close(self) -> None:
        """Stop planning."""


_WORKER_RUNTIME: dict[str, LearningRuntime] = {}
WORKER_CLIP_CACHE = 70
"""Clips a planner or learning process keeps (ten queries' nodes). There a clip is only a
rating item's demo, of a query planned once, so the server's 4096 would only fill up (issue
32's soak: ~0.15 MB per planned item, up to ~85 MB per planner process)."""


def _process_ready() -> int:
    """A new worker's first call: unpickling it imports this module (numpy, the core, the
    planner's compiled functions), and it loads the selection's compiled pair path (issue 31:
    ~0.2 s from numba's cache), so a job's time limit counts the job only."""
    warm_selection_kernel()
    return os.getpid()


def _plan_in_worker(fn: Callable[[Any, LearningRuntime], Any], work: Any) -> Any:
    """Run ``fn(work, runtime)`` in a planner or learning process, with that process's own
    runtime (everything in-process: no further worker processes)."""
    if "runtime" not in _WORKER_RUNTIME:
        _WORKER_RUNTIME["runtime"] = LearningRuntime(
            planner_workers=0, clip_cache=WORKER_CLIP_CACHE
        )
    return fn(work, _WORKER_RUNTIME["runtime"])


def _warm_in_worker(config: StudyConfig) -> None:
    """Warm a learning process up for a study (its selector, the shared prior's scores)."""
    _plan_in_worker(lambda cfg, res: res.warm_up(cfg), config)


def _warm_planner(config: StudyConfig) -> None:
    """Warm a planner process up for a study: its query database and its world (driving:
    the compiled planner)."""
    _plan_in_worker(lambda cfg, res: res.warm_world(cfg), config)


class LearningRuntime:
    """Query databases and selectors per (path, acquisition), an LRU cache of clips, the
    learning processes (``learning_workers`` ≥ 1: an answer's posterior update and query
    selection run there, off the server's GIL, several participants' at once), the planner
    processes (rating items are planned there), the participants' per-process locks
    (``locks``) and the background planner, if any (``background``, set by
    ``app.study.session.background.start``; closed with the runtime)."""

    def __init__(
        self,
        *,
        selection_workers: int = 1,
        planner_workers: int = 0,
        learning_workers: int = 0,
        clip_cache: int = 4096,
        query_db_policy: QueryDbPolicy = ANYWHERE,
        job_timeout: float | None = None,
        step_deadline: float = 0.0,
    ) -> None:
        self.query_db_policy = query_db_policy  # checked by admin when a study is configured
        self.selection_workers = selection_workers
        self.planner_workers = planner_workers
        self.learning_workers = learning_workers
        # step_deadline: seconds a request waits for its numerical step before it answers with
        # the state as it is ("preparing"); 0 = until the step is done (``learning.inflight``)
        self.step_deadline = step_deadline
        self.in_flight = InFlight()
        self.locks = ParticipantLocks()
        self.background: Background | None = None
        # job_timeout: seconds one job may take in a learning or planner process (None: none)
        self._learning = (
            ProcessSlots(learning_workers, learning_worker_setup, job_timeout, _process_ready)
            if learning_workers > 0
            else None
        )
        self._planner = (
            ProcessSlots(planner_workers, exit_with_parent, job_timeout, _process_ready)
            if planner_workers > 0
            else None
        )
        self._warm_worlds: set[str] = set()
        self._core_warm = False
        self._dbs: dict[str, QueryDb] = {}
        self._paths: dict[str, str] = {}
        self._selectors: dict[tuple, LockedSelector] = {}
        self._clips: OrderedDict[tuple, dict] = OrderedDict()
        self._clip_cache = clip_cache
        self._lock = threading.Lock()
        # read-only activity counters for the monitoring heartbeat (app.study.research.monitoring)
        self._activity = {"selections_in_flight": 0, "plans_in_flight": 0}
        self._last: dict[str, datetime | None] = {"selection": None, "plan": None}

    def query_db(self, config: StudyConfig) -> QueryDb:
        """The study's query database, loaded once and checked against the stored checksum."""
        with self._lock:  # the resolved path of each configured one, found once per process
            key = self._paths.get(config.query_db)
        if key is None:
            key = str(Path(config.query_db).resolve())
            with self._lock:
                self._paths[config.query_db] = key
        with self._lock:
            if key not in self._dbs:
                if not Path(key).exists():
                    raise NotFoundError(f"query database {config.query_db} is missing")
                self._dbs[key] = load_query_database(key)
            db = self._dbs[key]
        if config.query_db_checksum and db.checksum != config.query_db_checksum:
            raise NotFoundError(f"query database {config.query_db} differs from the study's")
        return db

    def selector(self, config: StudyConfig) -> LockedSelector:
        """The selector of the study's database, acquisition and selection target, built once
        per process."""
        db = self.query_db(config)
        spec = config.model_spec()
        targeting = config.targeting()
        key = (db.checksum, config.acquisition, spec.modes, spec.subqueries, spec.G.tobytes())
        key += (targeting,)  # and its selection target (issue 29)
        with self._lock:  # one per database and model: the screening is chosen per call
            if key not in self._selectors:
                sel = QuerySelector(
                    db.features,
                    spec,
                    config.acquisition,
                    workers=self.selection_workers,
                    worker_setup=one_blas_thread,
                    targeting=targeting,
                )
                self._selectors[key] = LockedSelector(sel)
            return self._selectors[key]

    def select(self, config: StudyConfig, theta, weights, *, exclude, rng, shared=False):  # noqa: ANN001, ANN201
        """Select the next query for a study (``shared``: see LockedSelector.select; the
        study's ``first_query_pool`` is the pool)."""
        selector = self.selector(config)
        with self._counted("selections_in_flight", "selection"):
            return selector.select(
                theta,
                weights,
                exclude=exclude,
                rng=rng,
                shared=shared,
                screen=config.screening(),
                pool=config.first_query_pool_size(),
            )

    @contextmanager
    def _counted(self, counter: str, last: str) -> Iterator[None]:
        """Count the work in flight under ``counter``; on success stamp ``last``'s time."""
        with self._lock:
            self._activity[counter] += 1
        try:
            yield
            with self._lock:
                self._last[last] = datetime.now(UTC)
        finally:
            with self._lock:
                self._activity[counter] -= 1

    def activity(self) -> dict:
        """Selections and plans waiting or running in this process now, and when the last
        one of each finished (UTC, None before the first)."""
        with self._lock:
            return {
                **self._activity,
                "last_selection_at": self._last["selection"],
                "last_plan_at": self._last["plan"],
            }

    def warm_up(self, config: StudyConfig) -> None:
        """Build the study's selector (its worker processes start) and score the shared prior
        sample, so the first selection of every participant is ready before the first one
        (in every learning process, if any); start the planner processes with the study's
        query database, and warm the database's world up here and in them (its optional
        ``warm_up()``; driving: ``app.driving.warm``, clips and rating items, issue 27 item 2)."""
        self.warm_world(config)
        if not self._core_warm:
            post.warm_up()  # the SMC update's compiled kernels (issue 31)
            self._core_warm = True
        if self._planner is not None:
            self._planner.broadcast(_warm_planner, config)
        if self._learning is not None:
            self.query_db(config)  # this process's clips read it too
            self._learning.broadcast(_warm_in_worker, config)
            return
        spec = config.model_spec()
        prior = post.study_prior(spec, config.prior, config.prior_bound)
        smc, posterior = post.recompute(spec, self.query_db(config), 0, config.samples, [], prior)
        samples, weights = snapshots.samples_of(snapshots.encode(smc, posterior, 0))
        rng = np.random.default_rng(0)  # as learning.compute sees it: float32 samples, stored
        self.select(config, samples.astype(float), weights, exclude=[], rng=rng, shared=True)

    def warm_world(self, config: StudyConfig) -> None:
        """Load the study's query database and call its world's optional ``warm_up()``, once
        per world and process."""
        world = world_of_database(self.query_db(config))
        with self._lock:
            if world.name in self._warm_worlds:
                return
        warm_world(world)
        with self._lock:
            self._warm_worlds.add(world.name)

    def clip_seconds(self, config: StudyConfig) -> float | None:
        """How long the study's clips play at normal speed (its example clip's ``steps · dt``),
        or None if its query database cannot be read now."""
        try:
            clip = self.clip(config, config.example_query, 0)
            return float(clip["steps"]) * float(clip["dt"])
        except (NotFoundError, ValueError, OSError, IndexError, KeyError):
            return None

    def clips_cached(self, config: StudyConfig, db_query: int) -> bool:
        """Whether the clips of ``db_query`` are in this process's cache."""
        key = (self.query_db(config).checksum, db_query, 0)
        with self._lock:
            return key in self._clips

    def clip(self, config: StudyConfig, db_query: int, node: int) -> dict:
        """The JSON clip of one node of a database query, with its id ``"{query}:{node}"``."""
        db = self.query_db(config)
        key = (db.checksum, db_query, node)
        with self._lock:
            if key in self._clips:
                self._clips.move_to_end(key)
                return self._clips[key]
        if not 0 <= int(node) < db.n_nodes:
            raise IndexError(f"node {node} out of range [0, {db.n_nodes})")
        # One re-simulation of the query gives every node's clip (a sub-query shows three, the
        # next one three more of the same query), so all of them are kept at once.
        clips = [{"id": f"{db_query}:{n}", **c} for n, c in enumerate(db.query_clips(db_query))]
        with self._lock:
            for n, each in enumerate(clips):
                self._clips[(db.checksum, db_query, n)] = each
                self._clips.move_to_end((db.checksum, db_query, n))
            while len(self._clips) > self._clip_cache:
                self._clips.popitem(last=False)
        return clips[node]

    def learn(self, fn: Callable[[Any, LearningRuntime], Any], work: Any) -> Any:
        """``fn(work, runtime)`` (an answer's posterior update and selection) in the least
        busy learning process (``learning_workers`` ≥ 1; a process that died is replaced and
        the work run again) or in this thread (0). ``fn`` must be a module-level function and
        ``work`` picklable; the result is the same either way."""
        if self._learning is None:
            return fn(work, self)  # its selection is counted by ``select``
        # counted as the heartbeat's "selection" work: an update and (mostly) a selection
        with self._counted("selections_in_flight", "selection"):
            return self._learning.run(_plan_in_worker, fn, work, key=job_key(work))

    def plan(self, fn: Callable[[Any, LearningRuntime], Any], work: Any) -> Any:
        """``fn(work, runtime)`` in a planner process (``planner_workers`` ≥ 1, started on
        first use; a process that died is replaced and the work run again) or in this thread
        (0). ``fn`` must be a module-level function and ``work`` picklable."""
        with self._counted("plans_in_flight", "plan"):
            return self._plan(fn, work)

    def _plan(self, fn: Callable[[Any, LearningRuntime], Any], work: Any) -> Any:
        planner = self._planner
        if planner is None:
            return fn(work, self)
        return planner.run(_plan_in_worker, fn, work, key=job_key(work))

    def close(self) -> None:
        """Stop the background planner, then the selector, learning and planner worker
        processes (each learning or planner process finishes its job within
        ``workers.CLOSE_GRACE_S`` or is killed). Learning work is refused afterwards; a later
        plan starts new planner processes, as it always did."""
        if self.background is not None:
            self.background.close()
        self.in_flight.close()
        self.in_flight = InFlight()  # as the planner below: usable again after a close
        if self._learning is not None:
            self._learning.close()
        with self._lock:
            for sel in self._selectors.values():
                sel.selector.close()
            self._selectors.clear()
        with self._lock:  # stopped; as before, a later plan starts new planner processes
            planner = self._planner
            if planner is not None:
                self._planner = ProcessSlots(
                    self.planner_workers, exit_with_parent, planner.timeout, _process_ready
                )
        if planner is not None:
            planner.close()
