"""No silent waits (issue 27 item 2): a request waits for its numerical step up to
``step_deadline`` and otherwise answers "preparing" while the step goes on; the poll that finds
it done stores it, and nothing is computed twice or lost."""

from __future__ import annotations

import threading
import time
from concurrent import futures

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.study.learning.inflight import InFlight
from app.study.models import PosteriorSnapshot, RatingItem, ShownSubquery
from app.web.settings import Settings
from tests.web.helpers import Participant


def test_a_step_runs_once_and_its_result_waits_for_the_next_request():
    steps = InFlight(threads=2)
    gate, calls = threading.Event(), []

    def compute():
        calls.append(1)
        gate.wait(60)
        return "item"

    try:
        assert steps.wait("k", compute, 0.01) == (False, None)
        assert steps.wait("k", compute, 0.01) == (False, None)  # the same step, not a second
        assert steps.running() == 1
        gate.set()
        assert steps.wait("k", compute, 60) == (True, "item")
        assert calls == [1] and steps.running() == 0
        # taken a moment ago: a late joiner (the background planner) gets it, not a new step
        assert steps.wait("k", lambda: "again", 60) == (True, "item") and calls == [1]
    finally:
        gate.set()
        steps.close()


def test_a_result_taken_longer_ago_than_the_grace_is_computed_again(monkeypatch):
    from app.study.learning import inflight

    monkeypatch.setattr(inflight, "TAKEN_GRACE_S", -1.0)
    steps = InFlight(threads=1)
    try:
        assert steps.wait("k", lambda: "item", 60) == (True, "item")
        assert steps.wait("k", lambda: "again", 60) == (True, "again")
    finally:
        steps.close()


def test_a_step_that_raised_is_forgotten_and_raises_where_it_is_waited_for():
    steps = InFlight(threads=1)

    def broken():
        raise RuntimeError("planner failed")

    try:
        with pytest.raises(RuntimeError, match="planner failed"):
            steps.wait("k", broken, 60)
        assert steps.running() == 0
        assert steps.wait("k", lambda: 1, 60) == (True, 1)
    finally:
        steps.close()


def answered(env) -> int:  # noqa: ANN001
    """Answers stored (sub-queries with a choice)."""
    with Session(env.engine) as session:
        stmt = select(func.count()).where(ShownSubquery.choice.is_not(None))
        return int(session.scalar(stmt))


def gated(resources, name: str) -> threading.Event:  # noqa: ANN001
    """Hold every ``resources.<name>`` call (the real one runs once the event is set)."""
    gate, real = threading.Event(), getattr(resources, name)

    def held(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        assert gate.wait(120), "the test never opened the gate"
        return real(*args, **kwargs)

    setattr(resources, name, held)
    return gate


def test_a_slow_rating_item_answers_preparing_and_the_poll_stores_it(make_env):
    env = make_env(server={"step_deadline": 0.2}, n_queries=1, n_ratings=1)
    resources = env.app.state.resources
    gate = gated(resources, "plan")
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    last = p.answer_current("B")  # the update is quick; the item waits behind the gate
    assert last["phase"] == "rating" and last["step"]["kind"] == "preparing", last
    assert last["step"]["what"] == "rating" and last["step"]["message"]
    assert p.get().json()["step"]["kind"] == "preparing"  # still held: the poll says so too
    assert env.count(RatingItem) == 0 and answered(env) == 2  # no answer waits on it
    gate.set()
    state = p.state()  # polls as the page does, until the step is stored
    assert state["step"]["kind"] == "rating" and len(state["step"]["clips"]) == 5
    assert env.count(RatingItem) == 1 and resources.in_flight.running() == 0
    assert p.rate_current(5)["phase"] == "done"


def test_a_slow_update_answers_preparing_and_keeps_the_answer(make_env):
    env = make_env(server={"step_deadline": 0.2}, n_queries=2, n_ratings=0)
    resources = env.app.state.resources
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    gate = gated(resources, "learn")
    state = p.answer_current("A")  # query 1 is complete: its update is held
    assert state["phase"] == "learning" and state["step"]["kind"] == "preparing", state
    assert state["step"]["what"] == "query"
    assert answered(env) == 2 and env.count(PosteriorSnapshot) == 1  # the prior only
    gate.set()
    step = p.state()["step"]
    assert (step["kind"], step["query_index"], step["subquery"]) == (
        "subquery",
        1,
        1,
    )  # the second query (0-based)
    assert env.count(PosteriorSnapshot) == 2


def test_without_a_deadline_the_response_carries_the_step(make_env):
    env = make_env(n_queries=1, n_ratings=1)  # step_deadline=0: wait until done
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    state = p.answer_current("B")
    assert state["step"]["kind"] == "rating" and len(state["step"]["clips"]) == 5


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_bad_step_deadline_is_refused(bad):
    with pytest.raises(ValueError, match="step_deadline"):
        Settings(step_deadline=bad).validated()
    assert Settings().step_deadline == 2.0


def test_the_deadline_is_the_requests_not_each_steps():
    """A request that spent its deadline on one step does not wait a fresh one for the next
    (the last answer: update and selection, then the first rating item)."""
    from app.study.config import StudyConfig
    from app.study.learning import steps
    from app.study.learning.runtime import LearningRuntime
    from app.study.session.turn import Turn

    resources = LearningRuntime(step_deadline=600.0)
    turn = Turn(None, None, resources, StudyConfig(), deadline_at=time.monotonic() - 1.0)
    work = steps.RatingWork("p", 1, StudyConfig(), 0, None, [])
    gate, returned, out = threading.Event(), threading.Event(), []

    def step():
        out.append(turn._step(work, lambda _w: gate.wait(60) and "item"))
        returned.set()

    try:
        threading.Thread(target=step, daemon=True).start()
        assert returned.wait(60), "the step waited a fresh deadline"
        assert out == [(False, None)]  # still running: the request answers 'preparing'
        gate.set()
        assert resources.in_flight.wait(steps.work_key(work), lambda: "again", 60) == (True, "item")
    finally:
        gate.set()
        resources.close()


def test_a_late_item_is_planned_once_with_background_planning(make_env):
    env = make_env(server={"step_deadline": 0.2, "background_planning": True}, n_queries=1,
                   n_ratings=1)  # fmt: skip
    resources = env.app.state.resources
    calls, gate, real = [], threading.Event(), resources.plan

    def plan(fn, work):  # noqa: ANN001, ANN202
        calls.append(work.item_index)
        assert gate.wait(120), "the test never opened the gate"
        return real(fn, work)

    resources.plan = plan
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    assert p.answer_current("B")["step"]["kind"] == "preparing"  # the background joins it
    gate.set()
    assert p.state()["step"]["kind"] == "rating"
    assert calls.count(0) == 1, calls


def test_an_untaken_result_is_dropped_after_its_step_ended_but_never_the_one_asked_for(
    monkeypatch,
):
    from app.study.learning import inflight

    monkeypatch.setattr(inflight, "FORGET_AFTER_S", -1.0)  # every untaken result is stale
    steps, calls = InFlight(threads=2), []

    def compute(value):
        calls.append(value)
        return value

    try:
        gate = threading.Event()
        assert steps.wait("a", lambda: gate.wait(60) and compute("a"), 0.0) == (False, None)
        gate.set()
        # the poll for "a" takes its result, however long ago the step started or ended
        assert steps.wait("a", lambda: compute("again"), 60) == (True, "a")
        b_gate = threading.Event()
        assert steps.wait("b", lambda: b_gate.wait(60) and compute("b"), 0.0) == (False, None)
        b_gate.set()
        futures.wait([steps._steps["b"]], timeout=60)  # "b" ended; nobody takes it
        held = threading.Event()
        assert steps.wait("c", lambda: held.wait(60) and compute("c"), 0.0) == (False, None)
        assert steps.running() == 1  # "b" was dropped by that wait; "c" runs
        held.set()
        assert steps.wait("c", lambda: compute("c3"), 60) == (True, "c")
        assert calls == ["a", "b", "c"]
    finally:
        steps.close()
