"""Process-wide numerical resources: query databases, selectors, clips and the planner
processes, built once per process. Caches and pools only: policies (where a study's query
database may live) are passed in at construction."""

from __future__ import annotations

import hashlib
import logging
import multiprocessing as mp
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from app.core.acquisition import QuerySelector, Screening, Selection, choose_query
from app.core.model import ModelSpec, transition_prior
from app.core.parallel import exit_with_parent
from app.driving.querydb import QueryDatabase
from app.driving.warm import warm_up as warm_driving
from app.study import faults
from app.study.config import StudyConfig
from app.study.errors import NotFoundError
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.learning.inflight import InFlight


@dataclass(frozen=True)
class QueryDbPolicy:
    """Where a study's query database may live (None: anywhere) and its largest size."""

    dirs: tuple[Path, ...] | None = None
    max_bytes: int | None = None


ANYWHERE = QueryDbPolicy()
log = logging.getLogger(__name__)


def model_spec(config: StudyConfig) -> ModelSpec:
    """The ModelSpec of a study (d = 5 driving features)."""
    G = transition_prior(config.transition_prior, config.modes)
    return ModelSpec.create(config.modes, 5, config.subqueries, G)


def screening(config: StudyConfig) -> Screening | None:
    """The study's two-stage selection, or None to score every query on every sample."""
    if config.screen_particles <= 0:
        return None
    return Screening(config.screen_particles, config.screen_candidates)


def first_query_pool(config: StudyConfig) -> int:
    """How many of the best queries under the shared prior the first query is drawn from."""
    return int(getattr(config, "first_query_pool", 1) or 1)


SCORE_CACHE = 8  # scores kept per selector: the shared prior's (one per M and prior)


@dataclass
class LockedSelector:
    """A QuerySelector with a lock: its kernel's buffers and workers are not thread-safe.

    The scores of a posterior seen before (same samples and weights, byte for byte: in
    practice the shared prior sample of ``posterior.new_sampler``) are reused, so the first
    selection of every participant after the first costs no numerical work and never waits
    for the lock. Those are full scores (never screened); exclusions and ties are applied per
    call as ``QuerySelector.select`` does.
    """

    selector: QuerySelector
    lock: threading.Lock = field(default_factory=threading.Lock)
    scores: OrderedDict = field(default_factory=OrderedDict)
    guard: threading.Lock = field(default_factory=threading.Lock)

    def select(  # noqa: ANN201
        self,
        theta,  # noqa: ANN001
        weights,  # noqa: ANN001
        *,
        exclude: list[int],
        rng,  # noqa: ANN001
        shared: bool = False,
        screen=None,  # noqa: ANN001
        pool: int = 1,
    ):
        """Select the best query not excluded (see QuerySelector.select, with ``screen``);
        ``shared``: the posterior is one many participants have (the prior), so its scores
        are computed in full once and kept (no screening), and the query is drawn with
        ``rng`` among the ``pool`` best (``pick_from_pool``), so participants who share the
        prior do not all start with the same query."""
        if self.selector.method == "random" or not shared:
            with self.lock:
                return self.selector.select(theta, weights, exclude=exclude, rng=rng, screen=screen)
        key = _digest(theta, weights)
        with self.guard:
            cached = self.scores.get(key)
        if cached is None:
            with self.lock:
                with self.guard:
                    cached = self.scores.get(key)
                if cached is None:
                    cached = self.selector.scores(theta, weights)
        with self.guard:
            self.scores[key] = cached
            self.scores.move_to_end(key)
            while len(self.scores) > SCORE_CACHE:
                self.scores.popitem(last=False)
        return pick_from_pool(cached, self.selector.method, exclude, rng, pool)


def _digest(theta: np.ndarray, weights: np.ndarray | None) -> bytes:
    h = hashlib.sha256(np.ascontiguousarray(theta, dtype=float).tobytes())
    h.update(b"-" if weights is None else np.ascontiguousarray(weights, dtype=float).tobytes())
    return h.digest()


@dataclass
class PoolSelection(Selection):
    """A selection drawn from the ``pool`` best queries; ``rank`` is the chosen query's place
    among the allowed ones by score (0 = the best)."""

    rank: int = 0
    pool: int = 1


def pick_from_pool(
    all_scores: np.ndarray,
    method: str,
    exclude: list[int],
    rng: np.random.Generator,
    pool: int = 1,
) -> PoolSelection:
    """A query drawn uniformly with ``rng`` among the ``pool`` best allowed by precomputed
    scores (pool 1: the best, ties broken with ``rng``, as QuerySelector.select does).

    Every participant of a study starts from the same prior, so its scores are the same for
    all of them; with pool 1 everyone got the same first query (and one clip a person could
    not judge opened every session). The draw comes from the participant's own selection RNG,
    so the session still replays from its seed, and the rank is stored with the selection.
    """
    excluded = np.zeros(all_scores.shape[0], dtype=bool)
    excluded[list(exclude)] = True
    if excluded.all():
        raise ValueError("every query in the database has been asked")
    scores = all_scores.copy()
    scores[excluded] = np.nan
    idx, rank = choose_query(scores, method, rng, pool)  # the core's one selection rule
    return PoolSelection(idx, float(scores[idx]), scores, rank=rank, pool=max(1, pool))


_WORKER_RESOURCES: dict[str, Resources] = {}
_BLAS_LIMIT: list = []


def one_blas_thread() -> None:
    """Run first in every selection worker process: one BLAS thread. Its matrix products are
    small and several processes share the cores, so OpenBLAS threads only spin (measured: 5
    kernel passes over N = 10 000, M = 1000 took 1.30 CPU s with them, 1.02 without). The
    planner process keeps them: a rating item took 1.0 s with them, 1.5 s without (wall, one
    run), and the 50-participant rating benchmark waited no longer with them."""
    from threadpoolctl import threadpool_limits

    _BLAS_LIMIT.append(threadpool_limits(limits=1, user_api="blas"))


def _plan_in_worker(fn: Callable[[Any, Resources], Any], work: Any) -> Any:
    """Run ``fn(work, resources)`` in a planner or learning process, with that process's own
    resources (everything in-process: no further worker processes)."""
    if "resources" not in _WORKER_RESOURCES:
        _WORKER_RESOURCES["resources"] = Resources(planner_workers=0)
    return fn(work, _WORKER_RESOURCES["resources"])


def _warm_in_worker(config: StudyConfig) -> None:
    """Warm a learning process up for a study (its selector, the shared prior's scores)."""
    _plan_in_worker(lambda cfg, res: res.warm_up(cfg), config)


def _warm_planner(config: StudyConfig) -> None:
    """Warm a planner process up for a study: its query database and the compiled planner."""
    _plan_in_worker(lambda cfg, res: (warm_driving(), res.query_db(cfg)), config)


def learning_worker_setup() -> None:
    """Run first in every learning process: exit with the server, one BLAS thread (as the
    selection workers), and fault points that kill the server too (a crash test's SIGKILL
    "during selection" means the server's, wherever the selection runs)."""
    exit_with_parent()
    one_blas_thread()
    faults.kill_parent_too()


class JobTimeoutError(RuntimeError):
    """A job of a worker process took longer than its ``timeout``: the process was stopped and
    replaced, the job is not retried (its work is still pending; the request answers 503 and
    the page resends)."""


class JobHungError(RuntimeError):
    """The same job (same ``key``) already timed out ``HUNG_AFTER`` times: it is not run again
    (a pure function that hung twice on one input would hang again); the request is a 500,
    recorded for the monitoring page, instead of a 503 the page would resend for ever."""


HUNG_AFTER = 2  # timeouts of one job (by key) after which it is refused
_HUNG_KEYS = 1024  # keys of timed-out jobs remembered (oldest forgotten first)
CLOSE_GRACE_S = 10.0  # close(): a worker still busy after this is killed


class ProcessSlots:
    """``n`` worker processes, each its own single-process executor running one job at a
    time, so a job goes to the least busy one and a call can reach every process
    (``broadcast``: warm-up). A process that died is replaced and the job run once more (jobs
    are pure functions of their input). A job whose run (from the moment its process takes
    it, a started process) exceeds ``timeout`` seconds (None: no limit) has its process
    killed and replaced and raises :class:`JobTimeoutError`, so a hung process cannot hold
    the requests waiting for it (and their participants' locks) for ever; jobs waiting for
    the slot are not affected. A job ``key`` that timed out ``HUNG_AFTER`` times raises
    :class:`JobHungError` without running. Started on first use."""

    def __init__(
        self, n: int, initializer: Callable[[], None], timeout: float | None = None
    ) -> None:
        self._initializer = initializer
        self._slots: list[ProcessPoolExecutor | None] = [None] * n
        self._gates = [threading.Lock() for _ in range(n)]  # one job per process at a time
        self._busy = [0] * n  # jobs running or waiting for the gate, per slot
        self._lock = threading.Lock()
        self._closed = False
        self._timeouts: OrderedDict[Any, int] = OrderedDict()
        self.timeout = timeout

    def _executor(self, i: int) -> ProcessPoolExecutor:
        """Slot ``i``'s executor, its process started (under slot ``i``'s gate)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the worker processes are closed")
            ex = self._slots[i]
            fresh = ex is None
            if ex is None:
                ex = ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=mp.get_context("spawn"),
                    initializer=self._initializer,
                )
                self._slots[i] = ex
        if fresh:  # start the process, its initializer and imports outside any job's limit
            try:
                ex.submit(_process_ready).result()
            except (BrokenProcessPool, CancelledError):
                self._retire(i, ex, kill=False)
                raise
        return ex

    def _retire(self, slot: int, ex: ProcessPoolExecutor, *, kill: bool) -> None:
        """Take ``ex`` out of ``slot`` (a new process starts on its next job); ``kill``: stop
        its process first (it is hung, or too slow)."""
        with self._lock:
            if self._slots[slot] is ex:
                self._slots[slot] = None
        if kill:
            for proc in _processes_of(ex):
                proc.kill()
        ex.shutdown(wait=False, cancel_futures=True)

    def _run_on(self, i: int | None, fn: Callable[..., Any], *args: Any, key: Any = None) -> Any:  # noqa: ANN401
        with self._lock:
            if key is not None and self._timeouts.get(key, 0) >= HUNG_AFTER:
                raise JobHungError(f"this job timed out {HUNG_AFTER} times; it is not run again")
            slot = self._busy.index(min(self._busy)) if i is None else i
            self._busy[slot] += 1
        try:
            with self._gates[slot]:
                return self._run_gated(slot, fn, args, key)
        finally:
            with self._lock:
                self._busy[slot] -= 1

    def _run_gated(self, slot: int, fn: Callable[..., Any], args: tuple, key: Any) -> Any:  # noqa: ANN401
        for attempt in range(2):
            try:
                ex = self._executor(slot)
            except (BrokenProcessPool, CancelledError):  # it died starting: retired
                if attempt:
                    raise
                continue
            try:
                future, limit = ex.submit(fn, *args), self.timeout  # read once
                if not settled(future, limit):
                    self._timed_out(slot, ex, fn, key, limit)
                return future.result()  # its own exceptions (a TimeoutError too) as raised
            except (BrokenProcessPool, CancelledError):  # its process died (or was stopped)
                self._retire(slot, ex, kill=False)
                if attempt:
                    raise
        raise AssertionError("unreachable")

    def _timed_out(
        self, slot: int, ex: ProcessPoolExecutor, fn: Callable[..., Any], key: Any, limit: float
    ) -> None:  # noqa: ANN401
        log.error("a job of %s ran over %s s: its process is stopped", fn, limit)
        self._retire(slot, ex, kill=True)
        if key is not None:
            with self._lock:
                self._timeouts[key] = self._timeouts.get(key, 0) + 1
                self._timeouts.move_to_end(key)
                while len(self._timeouts) > _HUNG_KEYS:
                    self._timeouts.popitem(last=False)
        raise JobTimeoutError(
            f"a worker process took over {limit:g} s for one job; it was stopped and is replaced"
        )

    def pids(self) -> list[int]:
        """The pids of the processes started now."""
        with self._lock:
            return [pid for ex in self._slots if ex is not None for pid in _pids_of(ex)]

    def run(self, fn: Callable[..., Any], *args: Any, key: Any = None) -> Any:  # noqa: ANN401
        """``fn(*args)`` in the least busy process; its result (or its exception). ``key``
        names the job for :class:`JobHungError` (None: never refused)."""
        return self._run_on(None, fn, *args, key=key)

    def broadcast(self, fn: Callable[..., Any], *args: Any) -> list[Any]:
        """``fn(*args)`` once in every process (in parallel), their results in order."""
        results: list[Any] = [None] * len(self._slots)
        errors: list[BaseException] = []

        def one(i: int) -> None:
            try:
                results[i] = self._run_on(i, fn, *args)
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                errors.append(exc)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(len(self._slots))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
        return results

    def close(self, grace: float = CLOSE_GRACE_S) -> None:
        """Stop the processes: each finishes its job within ``grace`` seconds or is killed."""
        with self._lock:
            self._closed = True
            slots, self._slots = self._slots, [None] * len(self._slots)
        for ex in slots:
            if ex is None:
                continue
            # The executor's own table, not a copy: a process a racing job started before the
            # shutdown is in it too (shutdown drops the executor's reference to it, and no
            # process starts after shutdown).
            table = _process_table(ex)
            ex.shutdown(wait=False, cancel_futures=True)
            for proc in list(table.values()):
                proc.join(grace)
                if proc.is_alive():
                    proc.kill()
                    proc.join(grace)


def settled(future: Future, timeout: float | None) -> bool:
    """Whether ``future`` finished, failed or was cancelled within ``timeout`` seconds (None:
    waits until it does). Not ``concurrent.futures.wait``: a future that an executor's
    ``shutdown(cancel_futures=True)`` cancels is never "notified", so ``wait`` would not return
    for it (with no timeout: never; seen as a hung test when close() raced a submit). A done
    callback runs on every way a future ends, cancel() included."""
    ended = threading.Event()
    future.add_done_callback(lambda _f: ended.set())
    return ended.wait(timeout)


def _process_ready() -> int:
    """A new worker's first call: unpickling it imports this module (numpy, the core, the
    planner's compiled functions), so a job's time limit counts the job only."""
    return os.getpid()


def _job_key(work: Any) -> tuple | None:  # noqa: ANN401
    """What names a job for :class:`JobHungError`: the participant and the iteration (an
    update) or the item (a rating item); None for other work."""
    pid = getattr(work, "participant_id", None)
    if pid is None:
        return None
    return (type(work).__name__, pid, getattr(work, "iteration", getattr(work, "item_index", None)))


def _process_table(ex: ProcessPoolExecutor) -> dict[int, Any]:
    """An executor's private table of its processes (pid → ``multiprocessing.Process``), the
    object itself ({} once shut down): the standard library offers no other way to stop a hung
    worker."""
    table = getattr(ex, "_processes", None)
    return table if table is not None else {}


def _processes_of(ex: ProcessPoolExecutor) -> list[Any]:
    """The processes of an executor now (see :func:`_process_table`)."""
    return list(_process_table(ex).values())


def _pids_of(ex: ProcessPoolExecutor) -> list[int]:
    return [p.pid for p in _processes_of(ex) if p.pid is not None]


class Resources:
    """Query databases and selectors per (path, acquisition), an LRU cache of clips, the
    learning processes (``learning_workers`` ≥ 1: an answer's posterior update and query
    selection run there, off the server's GIL, several participants' at once) and the planner
    processes (rating items are planned there)."""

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
        # job_timeout: seconds one job may take in a learning or planner process (None: none)
        self._learning = (
            ProcessSlots(learning_workers, learning_worker_setup, job_timeout)
            if learning_workers > 0
            else None
        )
        self._planner = (
            ProcessSlots(planner_workers, exit_with_parent, job_timeout)
            if planner_workers > 0
            else None
        )
        self._driving_warm = False
        self._dbs: dict[str, QueryDatabase] = {}
        self._paths: dict[str, str] = {}
        self._selectors: dict[tuple, LockedSelector] = {}
        self._clips: OrderedDict[tuple, dict] = OrderedDict()
        self._clip_cache = clip_cache
        self._lock = threading.Lock()
        # read-only activity counters for the monitoring heartbeat (app.study.research.monitoring)
        self._activity = {"selections_in_flight": 0, "plans_in_flight": 0}
        self._last: dict[str, datetime | None] = {"selection": None, "plan": None}

    def query_db(self, config: StudyConfig) -> QueryDatabase:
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
        with self._lock:  # one per database and model: the screening is chosen per call
            if key not in self._selectors:
                sel = QuerySelector(
                    db.features,
                    spec,
                    config.acquisition,
                    workers=self.selection_workers,
                    worker_setup=one_blas_thread,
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
                screen=screening(config),
                pool=first_query_pool(config),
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
        query database, and load the compiled driving world here and in them
        (``app.driving.warm``: clips and rating items, issue 27 item 2)."""
        if not self._driving_warm:
            warm_driving()
            self._driving_warm = True
        if self._planner is not None:
            self._planner.broadcast(_warm_planner, config)
        if self._learning is not None:
            self.query_db(config)  # this process's clips read it too
            self._learning.broadcast(_warm_in_worker, config)
            return
        spec = model_spec(config)
        prior = post.study_prior(spec, config.prior, config.prior_bound)
        smc, posterior = post.recompute(spec, self.query_db(config), 0, config.samples, [], prior)
        samples, weights = snapshots.samples_of(snapshots.encode(smc, posterior, 0))
        rng = np.random.default_rng(0)  # as learning.compute sees it: float32 samples, stored
        self.select(config, samples.astype(float), weights, exclude=[], rng=rng, shared=True)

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

    def learn(self, fn: Callable[[Any, Resources], Any], work: Any) -> Any:
        """``fn(work, resources)`` (an answer's posterior update and selection) in the least
        busy learning process (``learning_workers`` ≥ 1; a process that died is replaced and
        the work run again) or in this thread (0). ``fn`` must be a module-level function and
        ``work`` picklable; the result is the same either way."""
        if self._learning is None:
            return fn(work, self)  # its selection is counted by ``select``
        # counted as the heartbeat's "selection" work: an update and (mostly) a selection
        with self._counted("selections_in_flight", "selection"):
            return self._learning.run(_plan_in_worker, fn, work, key=_job_key(work))

    def plan(self, fn: Callable[[Any, Resources], Any], work: Any) -> Any:
        """``fn(work, resources)`` in a planner process (``planner_workers`` ≥ 1, started on
        first use; a process that died is replaced and the work run again) or in this thread
        (0). ``fn`` must be a module-level function and ``work`` picklable."""
        with self._counted("plans_in_flight", "plan"):
            return self._plan(fn, work)

    def _plan(self, fn: Callable[[Any, Resources], Any], work: Any) -> Any:
        planner = self._planner
        if planner is None:
            return fn(work, self)
        return planner.run(_plan_in_worker, fn, work, key=_job_key(work))

    def close(self) -> None:
        """Stop selector, learning and planner worker processes (each learning or planner
        process finishes its job within ``CLOSE_GRACE_S`` or is killed). Learning work is
        refused afterwards; a later plan starts new planner processes, as it always did."""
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
                    self.planner_workers, exit_with_parent, planner.timeout
                )
        if planner is not None:
            planner.close()
