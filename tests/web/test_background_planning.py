"""Rating items: the one a participant needs planned in the request (the last learning answer's
response carries the first item; ``preparing`` only when planning fails), the next one planned
ahead when ``background_planning`` is on, and the planner process."""

from __future__ import annotations

import dataclasses
import threading
import time
from functools import partial

import pytest
from sqlalchemy import select

from app.study import learning
from app.study.config import participant_config
from app.study.db import make_sessionmaker
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant as ParticipantRow
from app.study.models import RatingItem
from app.study.session.background import AHEAD, URGENT
from app.web.settings import Settings
from tests.processes import alive
from tests.web import conftest
from tests.web.helpers import Participant

ITEM_COLUMNS = ("item_index", "db_query", "demo_clip", "clips", "variants")
# Tests here wait for conditions (an item stored, a job running, the planner idle). This bound
# only turns a broken planner into a failure instead of a hung run; it is no expectation of
# speed, so it is generous for a machine shared by several test runs (issue 11, item 10).
HANG_S = 600.0


@pytest.fixture
def ahead_env(make_env, monkeypatch):  # noqa: ANN001, ANN201
    """``make_env`` with ``background_planning`` on (the next item planned ahead)."""
    monkeypatch.setattr(conftest, "Settings", partial(Settings, background_planning=True))
    return make_env


def items_of(env, participant_id: str) -> list[RatingItem]:
    with make_sessionmaker(env.engine)() as session:
        stmt = select(RatingItem).where(RatingItem.participant_id == participant_id)
        return list(session.scalars(stmt.order_by(RatingItem.item_index)))


def wait_for_items(env, participant_id: str, count: int, timeout: float = HANG_S) -> None:
    deadline = time.monotonic() + timeout
    while len(items_of(env, participant_id)) < count:
        assert time.monotonic() < deadline, "the rating item was not planned in the background"
        time.sleep(0.05)
    wait_idle(env, deadline)


def wait_idle(env, deadline: float) -> None:
    while not env.app.state.resources.background.idle():  # its transaction has ended too
        assert time.monotonic() < deadline
        time.sleep(0.05)


def planned_when_needed(env, participant_id: str, item_index: int) -> learning.RatingItemRow:
    """Rating item ``item_index`` planned as the request path plans it (no item ahead)."""
    earlier = [item.db_query for item in items_of(env, participant_id)[:item_index]]
    with make_sessionmaker(env.engine)() as session:  # (one pooled connection: none nested)
        participant = session.get_one(ParticipantRow, participant_id)
        config = participant_config(participant)
        final = learning.snapshot_row(
            session=session, participant_id=participant_id, iteration=config.n_queries
        )
        chosen = [
            c.db_query for c in learning.selections(session=session, participant_id=participant_id)
        ]
        work = learning.RatingWork(
            participant_id,
            participant.seed,
            config,
            item_index,
            learning.SnapshotRow(**{c: getattr(final, c) for c in learning.SNAPSHOT_COLUMNS}),
            learning.exclude_of(config, chosen + earlier),
        )
    return learning.plan_rating_item(work, LearningRuntime())


def finish_learning(env) -> Participant:
    """A participant through the N = 1 query; the response to the last answer carries the
    first rating item (planned in that request)."""
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    state = p.answer_current("A")
    assert state["phase"] == "rating", state
    assert state["step"]["kind"] == "rating" and state["step"]["item_index"] == 0, state
    return p


def test_the_next_item_is_ready_before_the_participant_answers(ahead_env):
    env = ahead_env(n_queries=1, n_ratings=3)
    p = finish_learning(env)
    wait_for_items(env, p.id, 2)  # item 1 is planned while item 0 is being rated
    items = items_of(env, p.id)
    assert [i.answered_at for i in items] == [None, None]
    for item in items:  # ahead or not, an item is the one planned when needed, bit for bit
        expected = planned_when_needed(env, p.id, item.item_index)
        assert {c: getattr(item, c) for c in ITEM_COLUMNS} == {
            c: getattr(expected, c) for c in ITEM_COLUMNS
        }
    assert p.state()["step"]["item_index"] == 0  # the item ahead is not shown early
    early = {clip["id"]: 4 for clip in items[1].clips}  # the item ahead's real clip ids
    too_early = p.post("ratings", {"item_index": 1, "ratings": early, "rt_ms": 10})
    assert too_early.status_code == 409, too_early.text
    state = p.rate_current(5)
    assert state["step"]["kind"] == "rating" and state["step"]["item_index"] == 1
    assert state["step"]["clips"] == items[1].clips  # served as prepared
    wait_for_items(env, p.id, 3)
    state = p.rate_current(3)
    assert state["step"]["item_index"] == 2
    assert p.rate_current(4)["phase"] == "done"
    items = items_of(env, p.id)
    assert [i.item_index for i in items] == [0, 1, 2] and all(i.answered_at for i in items)
    assert env.app.state.resources.background.prepared == {URGENT: 0, AHEAD: 2}


def test_the_export_says_when_an_item_planned_ahead_was_shown(ahead_env):
    from tests.web.helpers import ADMIN

    env = ahead_env(n_queries=1, n_ratings=2)
    p = finish_learning(env)
    wait_for_items(env, p.id, 2)
    time.sleep(0.05)
    p.rate_current(5)
    p.rate_current(2)
    items = items_of(env, p.id)
    assert items[1].created_at < items[0].answered_at  # planned before it could be shown
    rows = env.client().get("/api/v1/admin/studies/test/export/ratings.json", headers=ADMIN).json()
    shown = {r["item_index"]: r["shown_at"] for r in rows}
    answered = {r["item_index"]: r["answered_at"] for r in rows}
    assert shown[1] == answered[0] and shown[0] < answered[0]


def test_the_planner_process_plans_what_this_thread_plans(ahead_env):
    env = ahead_env(n_queries=1, n_ratings=2)
    p = finish_learning(env)
    wait_for_items(env, p.id, 2)
    with make_sessionmaker(env.engine)() as session:
        participant = session.get_one(ParticipantRow, p.id)
        session.query(RatingItem).filter(RatingItem.item_index == 1).delete()
        session.commit()
        work = learning.pending_work(session=session, participant=participant, ahead=True)
    assert isinstance(work, learning.RatingWork) and work.item_index == 1
    # Other seeds: other demo queries and weights, so more items where a last bit could send
    # an optimisation elsewhere (CI found a kernel compiled here and the same one loaded from
    # numba's cache in the planner process rounding differently; see compiled.objective._FAST).
    works = [work, *(dataclasses.replace(work, seed=work.seed + i) for i in range(1, 8))]
    local = LearningRuntime()
    in_thread = [local.plan(learning.plan_rating_item, w) for w in works]
    resources = LearningRuntime(planner_workers=1)
    try:
        in_process = [resources.plan(learning.plan_rating_item, w) for w in works]
        again = resources.plan(learning.plan_rating_item, work)  # the same process, reused
    finally:
        resources.close()
    assert len({item.db_query for item in in_thread}) > 1  # the seeds make other items
    for mine, theirs in zip(in_thread, in_process, strict=True):
        for column in ITEM_COLUMNS:
            assert getattr(theirs, column) == getattr(mine, column), column
    for column in ITEM_COLUMNS:
        assert getattr(again, column) == getattr(in_thread[0], column)


def test_nothing_is_planned_ahead_of_the_last_item_or_after_the_study(ahead_env):
    env = ahead_env(n_queries=1, n_ratings=1)
    p = finish_learning(env)
    wait_idle(env, time.monotonic() + HANG_S)
    planner = env.app.state.resources.background
    assert planner.prepare(p.id) is None  # one item in all: nothing ahead
    assert p.rate_current(4)["phase"] == "done"
    assert planner.prepare(p.id) is None
    assert planner.prepare("no-such-participant") is None
    assert len(items_of(env, p.id)) == 1 and planner.prepared == {URGENT: 0, AHEAD: 0}


def test_by_default_nothing_is_planned_outside_a_request(make_env):
    """The default configuration has no background planner (no per-process queue): each item
    is planned by the request that needs it (the last answer, then each rating)."""
    env = make_env(n_queries=1, n_ratings=1)
    assert env.app.state.resources.background is None
    p = finish_learning(env)
    assert len(items_of(env, p.id)) == 1
    assert p.rate_current(4)["phase"] == "done"


def test_every_item_comes_with_the_response_that_needs_it(make_env):
    env = make_env(n_queries=1, n_ratings=3)
    p = finish_learning(env)
    for index in (1, 2):
        assert len(items_of(env, p.id)) == index  # nothing planned ahead
        state = p.rate_current(5)
        assert state["step"]["kind"] == "rating" and state["step"]["item_index"] == index
    assert p.rate_current(4)["phase"] == "done"
    for item in items_of(env, p.id):
        expected = planned_when_needed(env, p.id, item.item_index)
        assert {c: getattr(item, c) for c in ITEM_COLUMNS} == {
            c: getattr(expected, c) for c in ITEM_COLUMNS
        }


def failing_once(resources: LearningRuntime) -> threading.Event:
    """Make the next ``resources.plan`` raise; the returned event is set when it has."""
    failed, real = threading.Event(), resources.plan

    def plan(fn, work):  # noqa: ANN001, ANN202
        if not failed.is_set():
            failed.set()
            raise RuntimeError("planner crashed (test)")
        return real(fn, work)

    resources.plan = plan
    return failed


def test_a_failed_plan_shows_preparing_and_the_next_poll_plans_it(make_env):
    """Planning fails in the last answer's request: the answer is kept, the state says what is
    being prepared, and the page's next poll plans the item."""
    env = make_env(n_queries=1, n_ratings=1)
    failed = failing_once(env.app.state.resources)
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    state = p.answer_current("A")
    assert failed.is_set()
    assert state["phase"] == "rating" and state["progress"] == {"done": 0, "total": 1}
    step = state["step"]
    assert step["kind"] == "preparing" and step["what"] == "rating" and step["item_index"] == 0
    assert "rating 1" in step["message"] and "a few seconds" in step["message"]
    assert items_of(env, p.id) == []
    state = p.get().json()
    assert state["step"]["kind"] == "rating" and state["step"]["item_index"] == 0
    assert p.rate_current(4)["phase"] == "done"


def test_a_failed_plan_is_handed_to_the_background_planner(ahead_env):
    env = ahead_env(n_queries=1, n_ratings=2)
    failing_once(env.app.state.resources)
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    assert p.answer_current("A")["step"]["kind"] == "preparing"
    wait_for_items(env, p.id, 2)  # urgent (item 0), then ahead (item 1)
    assert env.app.state.resources.background.prepared == {URGENT: 1, AHEAD: 1}
    assert p.state()["step"]["item_index"] == 0


CHILD = """
import operator, sys
import numpy as np
from app.core.acquisition import QuerySelector
from app.core.model import ModelSpec
from app.study.learning.runtime import LearningRuntime
from app.study.learning.workers import one_blas_thread

resources = LearningRuntime(planner_workers=1)
assert resources.plan(operator.is_, None) is False  # the planner process is up
spec = ModelSpec.create(2, 5, 2)
feats = np.random.default_rng(0).uniform(-1, 1, size=(64, 7, 5))
selector = QuerySelector(feats, spec, "information", workers=2, worker_setup=one_blas_thread)
selector.scores(np.zeros((8, spec.n_params)))  # the selection workers are up
pids = [*resources._planner.pids(), *selector.kernel._pool._processes]
print(" ".join(map(str, pids)), flush=True)
sys.stdin.read()  # wait to be killed
"""


def test_worker_processes_exit_when_the_server_is_killed():
    """A SIGKILLed server cannot stop its planner and selection workers; they notice the
    parent is gone and exit on their own (they used to linger, idle, after the fault tests)."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD], cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE
    )
    try:
        pids = [int(p) for p in child.stdout.readline().split()]
        assert len(pids) == 3 and all(alive(pid) for pid in pids)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
        deadline = time.monotonic() + 15
        while any(alive(pid) for pid in pids):
            assert time.monotonic() < deadline, "a worker outlived its killed parent"
            time.sleep(0.1)
    finally:
        if child.poll() is None:
            child.kill()
