"""Per-process resources of the learning turn (``app.study.learning.runtime``) without HTTP.

The query databases are loaded once and checked against the study's checksum; the shared
prior's scores are computed once per selector and reused; the first query is drawn from a
pool of the best; clips are cached with a bound; rating items are planned in a planner
process that is replaced when it dies. Real databases, selectors and processes throughout.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.core.acquisition import Screening
from app.driving.querydb import QueryDatabase
from app.study.config import StudyConfig
from app.study.errors import NotFoundError, StudyError
from app.study.learning import RatingWork, plan_rating_item, snapshots
from app.study.learning import posterior as post
from app.study.learning.runtime import (
    ANYWHERE,
    WORKER_CLIP_CACHE,
    LearningRuntime,
    QueryDbPolicy,
)
from app.study.learning.selection import SCORE_CACHE, pick_from_pool
from app.study.learning.workers import (
    HUNG_AFTER,
    JobHungError,
    JobTimeoutError,
    ProcessSlots,
    settled,
)
from tests.processes import gone
from tests.study import planner_tasks

M = 40


@pytest.fixture(scope="module")
def config(query_db_path: Path) -> StudyConfig:
    """A small study on the shared query database (its checksum stored, as admin does)."""
    checksum = QueryDatabase.load(query_db_path).checksum
    return StudyConfig(
        query_db=str(query_db_path),
        query_db_checksum=checksum,
        samples=M,
        n_queries=2,
        n_ratings=1,
        planner_restarts=1,
    )


@pytest.fixture
def resources():  # noqa: ANN201
    """LearningRuntime of this process, closed after the test."""
    made = LearningRuntime()
    yield made
    made.close()


def prior_sample(config: StudyConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The shared prior sample as ``steps.compute`` sees it (float32 samples, stored)."""
    spec = config.model_spec()
    prior = post.study_prior(spec, config.prior, config.prior_bound)
    row = snapshots.encode(*post.recompute(spec, None, seed, config.samples, [], prior), 0)
    samples, weights = snapshots.samples_of(row)
    return samples.astype(float), weights


# --- the study's model and selection settings ------------------------------------------------


def test_the_model_spec_follows_the_studys_k_s_and_g() -> None:
    spec = StudyConfig(modes=3, subqueries=2, transition_prior="identity").model_spec()
    assert (spec.modes, spec.features, spec.subqueries) == (3, 5, 2)
    np.testing.assert_array_equal(spec.G, np.eye(3))
    uniform = StudyConfig(modes=2).model_spec()
    np.testing.assert_allclose(uniform.G, np.full((2, 2), 0.5))
    np.testing.assert_allclose(uniform.G.sum(axis=1), 1.0)


def test_screening_is_off_at_zero_particles_and_follows_the_settings() -> None:
    assert StudyConfig(screen_particles=0).screening() is None
    assert StudyConfig(screen_particles=64, screen_candidates=32).screening() == Screening(64, 32)


def test_the_first_query_pool_is_at_least_one() -> None:
    assert StudyConfig(first_query_pool=16).first_query_pool_size() == 16
    assert StudyConfig(first_query_pool=1).first_query_pool_size() == 1
    assert replace(StudyConfig(), first_query_pool=0).first_query_pool_size() == 1
    # configurations stored before the pool existed choose the best, as they did then
    assert StudyConfig.from_json({"samples": 100}).first_query_pool_size() == 1


def test_the_default_policy_allows_any_place_and_size() -> None:
    assert QueryDbPolicy() == ANYWHERE and ANYWHERE.dirs is None and ANYWHERE.max_bytes is None
    assert LearningRuntime().query_db_policy is ANYWHERE
    policy = QueryDbPolicy((Path("/srv/data"),), 1000)
    assert LearningRuntime(query_db_policy=policy).query_db_policy is policy


# --- pick_from_pool: the first query drawn among the best ------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    scores=hnp.arrays(np.float64, st.integers(2, 40), elements=st.floats(-5, 5, width=32)),
    method=st.sampled_from(["information", "volume"]),
    pool=st.integers(0, 12),
    seed=st.integers(0, 2**16),
    data=st.data(),
)
def test_a_pooled_pick_is_an_allowed_query_among_the_pool_best(  # noqa: PLR0913
    scores, method, pool, seed, data
) -> None:  # noqa: ANN001
    n = scores.shape[0]
    exclude = data.draw(st.lists(st.integers(0, n - 1), max_size=n - 1, unique=True))
    before = scores.copy()
    choice = pick_from_pool(scores, method, exclude, np.random.default_rng(seed), pool)
    np.testing.assert_array_equal(scores, before)  # the cached scores are not changed
    assert choice.index not in exclude and 0 <= choice.index < n
    assert choice.pool == max(1, pool) and choice.score == scores[choice.index]
    assert np.all(np.isnan(choice.scores[exclude]))
    allowed = np.setdiff1d(np.arange(n), exclude)
    better = scores[allowed] if method == "information" else -scores[allowed]
    target = better[np.searchsorted(allowed, choice.index)]
    strictly_better = int(np.count_nonzero(better > target))
    assert 0 <= choice.rank < min(max(1, pool), allowed.size)
    assert strictly_better <= choice.rank  # no more than `rank` allowed queries beat it
    if pool <= 1:
        assert choice.rank == 0 and target == better.max()


def test_a_pooled_pick_replays_from_the_participants_rng() -> None:
    scores = np.linspace(0, 1, 50)
    picks = {
        pick_from_pool(scores, "information", [], np.random.default_rng(s), 8).index
        for s in range(40)
    }
    assert picks <= set(range(42, 50)) and len(picks) > 3  # the 8 best, and not always one
    again = [pick_from_pool(scores, "information", [], np.random.default_rng(3), 8) for _ in "ab"]
    assert again[0].index == again[1].index and again[0].rank == again[1].rank


def test_a_pick_with_every_query_excluded_is_refused() -> None:
    with pytest.raises(ValueError, match="every query in the database has been asked"):
        pick_from_pool(np.zeros(3), "information", [0, 1, 2], np.random.default_rng(0), 1)


# --- query databases -------------------------------------------------------------------------


def test_a_query_database_is_loaded_once_per_file(
    config, resources, query_db_path, monkeypatch
) -> None:  # noqa: ANN001
    db = resources.query_db(config)
    assert len(db) == 300 and db.checksum == config.query_db_checksum
    assert resources.query_db(config) is db
    monkeypatch.chdir(query_db_path.parent)  # a relative path to the same file: the same one
    assert resources.query_db(replace(config, query_db=query_db_path.name)) is db


def test_a_missing_query_database_is_a_clear_not_found(config, resources, tmp_path) -> None:  # noqa: ANN001
    missing = str(tmp_path / "gone.npz")
    with pytest.raises(NotFoundError, match="gone.npz is missing") as caught:
        resources.query_db(replace(config, query_db=missing))
    assert caught.value.status == 404 and isinstance(caught.value, StudyError)


def test_a_query_database_that_differs_from_the_studys_is_refused(config, resources) -> None:  # noqa: ANN001
    changed = replace(config, query_db_checksum="0" * 64)
    with pytest.raises(NotFoundError, match="differs from the study's"):
        resources.query_db(changed)
    assert resources.query_db(config).checksum == config.query_db_checksum  # still usable
    assert resources.query_db(replace(config, query_db_checksum="")) is resources.query_db(config)


# --- selectors and the shared prior's scores -------------------------------------------------


def test_one_selector_per_database_acquisition_and_model(config, resources) -> None:  # noqa: ANN001
    selector = resources.selector(config)
    assert resources.selector(config) is selector
    assert resources.selector(replace(config, samples=2 * M)) is selector  # M is per call
    assert resources.selector(replace(config, acquisition="volume")) is not selector
    assert resources.selector(replace(config, transition_prior="identity")) is not selector
    assert selector.selector.method == "information"


def test_the_shared_priors_scores_are_computed_once_and_select_as_a_full_scoring(
    config,
    resources,  # noqa: ANN001
) -> None:
    theta, weights = prior_sample(config)
    locked = resources.selector(config)
    exclude = [0, 1]
    first = locked.select(
        theta, weights, exclude=exclude, rng=np.random.default_rng(5), shared=True
    )
    assert len(locked.scores) == 1
    cached = next(iter(locked.scores.values()))
    again = locked.select(
        theta, weights, exclude=exclude, rng=np.random.default_rng(5), shared=True
    )
    assert len(locked.scores) == 1 and next(iter(locked.scores.values())) is cached
    assert (again.index, again.rank) == (first.index, first.rank)
    full = locked.selector.scores(theta, weights)
    np.testing.assert_array_equal(cached, full)
    fresh = pick_from_pool(full, "information", exclude, np.random.default_rng(5), 1)
    assert first.index == fresh.index and first.index not in exclude
    assert first.score == pytest.approx(np.nanmax(np.delete(full, exclude)))


def test_scores_of_a_participants_own_posterior_are_not_kept(config, resources) -> None:  # noqa: ANN001
    theta, weights = prior_sample(config)
    locked = resources.selector(config)
    rng = np.random.default_rng(0)
    choice = locked.select(theta, weights, exclude=[3], rng=rng, shared=False, screen=None)
    assert len(locked.scores) == 0 and choice.index != 3
    full = locked.selector.scores(theta, weights)
    full[3] = np.nan
    assert choice.index == int(np.nanargmax(full))


def test_the_score_cache_keeps_the_most_recent_posteriors_only(config, resources) -> None:  # noqa: ANN001
    theta, weights = prior_sample(config)
    locked = resources.selector(config)
    for i in range(SCORE_CACHE + 3):
        shifted = np.clip(theta + 1e-3 * i, -1, 1)
        locked.select(shifted, weights, exclude=[], rng=np.random.default_rng(i), shared=True)
    assert len(locked.scores) == SCORE_CACHE
    newest = np.clip(theta + 1e-3 * (SCORE_CACHE + 2), -1, 1)
    locked.select(newest, weights, exclude=[], rng=np.random.default_rng(0), shared=True)
    assert len(locked.scores) == SCORE_CACHE  # a hit adds nothing


def test_a_random_acquisition_keeps_no_scores_and_avoids_excluded_queries(
    config, resources
) -> None:  # noqa: ANN001
    cfg = replace(config, acquisition="random")
    theta, weights = prior_sample(cfg)
    locked = resources.selector(cfg)
    exclude = list(range(0, 300, 2))
    picks = {
        locked.select(
            theta, weights, exclude=exclude, rng=np.random.default_rng(s), shared=True
        ).index
        for s in range(25)
    }
    assert len(locked.scores) == 0 and not picks & set(exclude) and len(picks) > 5


def test_the_first_selection_is_drawn_from_the_studys_pool(config, resources) -> None:  # noqa: ANN001
    cfg = replace(config, first_query_pool=10)
    theta, weights = prior_sample(cfg)
    full = resources.selector(cfg).selector.scores(theta, weights)
    best10 = set(np.argsort(-full, kind="stable")[:10].tolist())
    ranks = set()
    for seed in range(30):
        choice = resources.select(
            cfg, theta, weights, exclude=[], rng=np.random.default_rng(seed), shared=True
        )
        assert choice.index in best10 and choice.pool == 10
        ranks.add(choice.rank)
    assert len(ranks) > 3 and max(ranks) < 10


def test_warm_up_scores_the_shared_prior_a_first_selection_then_reuses(config, resources) -> None:  # noqa: ANN001
    resources.warm_up(config)
    locked = resources.selector(config)
    assert len(locked.scores) == 1
    theta, weights = prior_sample(config, seed=123)  # any participant: the same prior sample
    resources.select(
        config, theta, weights, exclude=[0, 1], rng=np.random.default_rng(1), shared=True
    )
    assert len(locked.scores) == 1


def test_close_releases_the_selectors_and_new_ones_can_be_built(config) -> None:  # noqa: ANN001
    made = LearningRuntime()
    first = made.selector(config)
    made.close()
    second = made.selector(config)
    assert second is not first
    made.close()


# --- clips -----------------------------------------------------------------------------------


def test_a_clip_is_the_databases_with_its_id(config, resources) -> None:  # noqa: ANN001
    db = resources.query_db(config)
    clip = resources.clip(config, 12, 4)
    assert clip == {"id": "12:4", **db.clip(12, 4)}
    assert resources.clip(config, 12, 4) is clip
    assert resources.clip(config, 12, 0) is resources.clip(
        config, 12, 0
    )  # one simulation: all nodes


@pytest.mark.parametrize("node", [-1, 7, 100])
def test_a_clip_of_a_node_outside_the_tree_is_refused(config, resources, node) -> None:  # noqa: ANN001
    with pytest.raises(IndexError, match="out of range"):
        resources.clip(config, 12, node)


@pytest.mark.parametrize("query", [-1, 300, 10**6])
def test_a_clip_of_a_query_outside_the_database_is_refused(config, resources, query) -> None:  # noqa: ANN001
    with pytest.raises(IndexError, match="query index"):
        resources.clip(config, query, 0)
    assert resources.clip(config, 299, 0)["id"] == "299:0"  # the last one exists


def test_the_clip_cache_is_bounded(config) -> None:  # noqa: ANN001
    small = LearningRuntime(clip_cache=2)
    try:
        first = small.clip(config, 20, 0)  # all seven nodes computed, the last two kept
        assert small.clip(config, 20, 6) is small.clip(config, 20, 6)
        again = small.clip(config, 20, 0)
        assert again == first and again is not first  # evicted, computed again
    finally:
        small.close()


# --- planning (in this thread, or in a planner process) --------------------------------------


def rating_work(config: StudyConfig, seed: int = 77) -> RatingWork:
    """The work of a participant's first rating item after two answered queries."""
    spec, db = config.model_spec(), QueryDatabase.load(config.query_db)
    answered = [post.AnsweredQuery(5, ["A", "B"]), post.AnsweredQuery(9, ["B", "B"])]
    final = snapshots.encode(*post.recompute(spec, db, seed, config.samples, answered), 2)
    return RatingWork("p", seed, config, 0, final, [0, 1, 5, 9])


def test_planning_without_workers_runs_in_this_thread(config, resources) -> None:  # noqa: ANN001
    assert resources.plan(planner_tasks.where, 21) == (os.getpid(), 42, 0)


def test_a_dead_planner_process_is_replaced_once_then_the_failure_is_raised(tmp_path) -> None:  # noqa: ANN001
    made = LearningRuntime(planner_workers=1)
    try:
        marker = tmp_path / "marker"
        survivor = made.plan(planner_tasks.die_once, str(marker))  # the first process died
        assert marker.exists() and survivor != os.getpid()  # the task ran again, elsewhere
        pid, doubled, workers = made.plan(planner_tasks.where, 4)
        assert (pid, doubled, workers) == (survivor, 8, 0)  # the new pool is kept
        with pytest.raises(BrokenProcessPool):  # dies in the survivor and in its replacement
            made.plan(planner_tasks.die_always, str(marker))
    finally:
        made.close()


def test_a_planner_process_keeps_few_clips(config) -> None:  # noqa: ANN001
    made = LearningRuntime(planner_workers=1)  # the server's cache keeps 4096 clips
    try:
        kept = made.plan(planner_tasks.clips_kept, (config, list(range(20))))
        assert kept == WORKER_CLIP_CACHE // 7  # seven nodes a query: the newest ten queries
    finally:
        made.close()


def test_a_rating_item_is_a_function_of_the_seed_and_the_final_posterior(config) -> None:  # noqa: ANN001
    made = LearningRuntime()
    try:
        work = rating_work(config)
        item = plan_rating_item(work, made)
        assert item.item_index == 0 and item.db_query not in work.exclude
        assert len(item.clips) == 2 * config.modes + 1 == len(item.variants)
        assert {c["id"] for c in item.clips} == set(item.variants)
        assert item.demo_clip["id"] == f"{item.db_query}:0"
        names = sorted(v["variant"] for v in item.variants.values())
        assert len(set(names)) == len(names)
        again = plan_rating_item(work, made)
        assert replace(again, seconds=0) == replace(item, seconds=0)
        other = plan_rating_item(replace(work, seed=78), made)
        assert other.clips != item.clips
    finally:
        made.close()


def test_the_prior_bound_setting_defaults_to_five_and_old_configs_keep_one() -> None:
    from app.study.config import check_config
    from app.study.errors import BadInputError

    assert StudyConfig().prior_bound == 5
    # configurations stored before the setting existed ran with the unit bound: they keep it
    assert StudyConfig.from_json({"samples": 100}).prior_bound == 1
    assert StudyConfig.from_json({"samples": 100, "prior_bound": 3}).prior_bound == 3
    for bad in (0, 21, 2.5, "5", True):
        with pytest.raises(BadInputError, match="prior_bound"):
            check_config(replace(StudyConfig(), prior_bound=bad))


def test_mode_jumps_default_to_yes_and_old_configs_keep_no() -> None:
    from app.study.config import check_config
    from app.study.errors import BadInputError

    assert StudyConfig().mode_jumps == "yes"
    # configurations stored before the setting existed ran without jumps: they keep that
    assert StudyConfig.from_json({"samples": 100}).mode_jumps == "no"
    assert StudyConfig.from_json({"samples": 100, "mode_jumps": "yes"}).mode_jumps == "yes"
    for bad in ("maybe", True, 1, None):
        with pytest.raises(BadInputError, match="mode_jumps"):
            check_config(replace(StudyConfig(), mode_jumps=bad))


def test_learning_processes_run_work_in_the_least_busy_process_and_replace_a_dead_one(
    tmp_path,  # noqa: ANN001
) -> None:
    made = LearningRuntime(learning_workers=2)
    try:
        pid, doubled, workers = made.learn(planner_tasks.where, 5)
        assert pid != os.getpid() and doubled == 10 and workers == 0  # in-process there
        assert made.activity()["selections_in_flight"] == 0
        # a job that waits for a file keeps one process busy: the next job goes to the other
        release, held = tmp_path / "release", []
        waiting = threading.Thread(
            target=lambda: held.append(made.learn(planner_tasks.wait_for, str(release)))
        )
        waiting.start()
        while made.activity()["selections_in_flight"] < 1:  # counted while it runs
            time.sleep(0.01)
        other = made.learn(planner_tasks.where, 2)[0]
        release.write_text("go")
        waiting.join()
        assert held[0] != other  # the two jobs ran in the two processes at once
        pids = set(made._learning.broadcast(planner_tasks.pid_of))  # every process once
        assert len(pids) == 2 and os.getpid() not in pids
        marker = tmp_path / "marker"
        survivor = made.learn(planner_tasks.die_once, str(marker))  # its process died
        assert marker.exists() and survivor != os.getpid()
        assert len(set(made._learning.broadcast(planner_tasks.pid_of))) == 2  # replaced
        with pytest.raises(BrokenProcessPool):  # dies in a process and in its replacement
            made.learn(planner_tasks.die_always, str(marker))
        assert made.learn(planner_tasks.where, 1)[1] == 2  # still serving
    finally:
        made.close()
    with pytest.raises(RuntimeError, match="closed"):  # no process starts after close()
        made.learn(planner_tasks.where, 1)


@pytest.mark.parametrize("kind", ["learning", "planner"])
def test_a_job_over_the_timeout_stops_its_process_and_the_next_job_gets_a_new_one(
    tmp_path,  # noqa: ANN001
    kind: str,
) -> None:
    made = LearningRuntime(learning_workers=1, planner_workers=1)
    run, slots = (made.learn, made._learning) if kind == "learning" else (made.plan, made._planner)
    never = str(tmp_path / "never")  # wait_for waits for a file nobody writes: it hangs
    try:
        first = run(planner_tasks.where, 1)[0]  # started with no limit
        assert slots.pids() == [first]
        slots.timeout = 2.0  # counted from when the process takes the job, not its start
        # A job queued behind the hung one waits for the slot and is not affected: it runs
        # in the replacement process once the hung one is stopped.
        behind: list = []
        queued = threading.Thread(target=lambda: behind.append(run(planner_tasks.where, 3)))
        with pytest.raises(JobTimeoutError, match="stopped"):
            waiter = threading.Timer(0.2, queued.start)  # while the hung job runs
            waiter.start()
            run(planner_tasks.wait_for, never)
        waiter.join()
        queued.join()
        assert behind and behind[0][0] not in (first, os.getpid()) and behind[0][1] == 6
        assert gone(first)  # killed
        assert slots.pids() == [behind[0][0]]
        # A job's own TimeoutError is its result, not a hang: the process stays.
        with pytest.raises(TimeoutError, match="own timeout"):
            run(planner_tasks.own_timeout, 1)
        assert slots.pids() == [behind[0][0]]
        slots.timeout = None
        pid, doubled, _ = run(planner_tasks.where, 2)
        assert pid == behind[0][0] and doubled == 4
        assert made.activity()["selections_in_flight"] == made.activity()["plans_in_flight"] == 0
    finally:
        made.close()


def test_a_job_that_timed_out_twice_is_refused_and_close_kills_a_hung_process(tmp_path) -> None:  # noqa: ANN001
    slots = ProcessSlots(1, int, timeout=1.0)
    never = str(tmp_path / "never")
    try:
        for _ in range(HUNG_AFTER):
            with pytest.raises(JobTimeoutError):
                slots.run(planner_tasks.wait_for, never, None, key=("p", 3))
        with pytest.raises(JobHungError, match="not run again"):
            slots.run(planner_tasks.wait_for, never, None, key=("p", 3))
        assert slots.pids() == []  # refused without starting a process
        others = slots.run(planner_tasks.where, 2, SimpleNamespace(planner_workers=0), key=("p", 4))
        assert others[1] == 4  # other jobs still run
        # close() with a job hanging: the process is killed after the grace period.
        slots.timeout = None
        with pytest.raises(JobHungError, match="not run again"):  # still refused, no limit set
            slots.run(planner_tasks.wait_for, never, None, key=("p", 3))
        ended: list[BaseException] = []

        def hang() -> None:
            try:
                slots.run(planner_tasks.wait_for, never, None)
            except (BrokenProcessPool, RuntimeError) as exc:  # killed, then closed
                ended.append(exc)

        hung = threading.Thread(target=hang)
        hung.start()
        while not slots.pids() or slots._busy[0] == 0:
            time.sleep(0.01)
        (pid,) = slots.pids()
        slots.close(grace=0.5)
        assert gone(pid)
        hung.join()
        assert len(ended) == 1  # the waiting request got an error, it did not hang
    finally:
        slots.close(grace=0.5)


def test_close_while_a_process_starts_stops_it_and_the_waiting_job_gets_an_error() -> None:
    slots = ProcessSlots(1, planner_tasks.slow_start)  # its start takes 3 s
    ended: list[str] = []

    def job() -> None:
        try:
            slots.run(planner_tasks.where, 1, None)
        except RuntimeError as exc:  # closed
            ended.append(str(exc))

    waiting = threading.Thread(target=job)
    waiting.start()
    while not slots.pids():  # the process exists, its initializer still running
        time.sleep(0.001)
    (pid,) = slots.pids()
    slots.close(grace=0.5)
    waiting.join()
    assert gone(pid) and len(ended) == 1 and "closed" in ended[0]


def test_a_job_cancelled_by_an_executors_shutdown_counts_as_settled() -> None:
    """The hang CI hit: close() shut an executor down (cancel_futures) between a job's submit
    and its start. Such a future is cancelled but never "notified", so
    ``concurrent.futures.wait`` does not return for it; the slots' wait must."""
    release = threading.Event()
    pool = ThreadPoolExecutor(max_workers=1)
    try:
        pool.submit(release.wait)  # holds the only thread
        queued = pool.submit(int)  # not started yet
        pool.shutdown(wait=False, cancel_futures=True)
        assert queued.cancelled()
        # (concurrent.futures.wait does not return for it: it is never "notified")
        assert settled(queued, None)  # returns at once (a hang here is the bug)
        assert not settled(Future(), 0.05)  # one that never ends is not, within its timeout
    finally:
        release.set()


def test_without_learning_processes_the_work_runs_in_this_thread() -> None:
    made = LearningRuntime()
    assert made.learn(planner_tasks.where, 3) == (os.getpid(), 6, 0)
