"""A participant's turn run without HTTP: the function every fault test is really about.

``session.turn`` takes both locks, commits the action before any posterior work, computes with
no transaction open and stores the result; the request path (``web.deps.Actor``) and the
background planner are thin callers of it.
"""

from __future__ import annotations

import pytest
from sqlalchemy import func, select

from app.study import studies
from app.study.config import StudyConfig
from app.study.db import make_sessionmaker
from app.study.learning import steps
from app.study.learning.runtime import LearningRuntime
from app.study.models import PosteriorSnapshot, QuerySelection, RatingItem
from app.study.models import ShownSubquery as Row
from app.study.session import flow, participants, turn
from app.study.session.turn import Action
from tests.web.helpers import SLUG, Participant


class Runner:
    """Runs a participant's actions as turns, each in a session of its own."""

    def __init__(self, env) -> None:  # noqa: ANN001
        self.sessions = make_sessionmaker(env.engine)
        self.resources = LearningRuntime()
        self.scheduled: list[tuple[str, bool]] = []
        with self.sessions() as session:
            study = studies.get_or_raise(session=session, slug=SLUG)
            participant, _token, created = participants.create_or_resume(
                session=session,
                study=study,
                external_id=None,
                params={},
                user_agent=None,
                cookie_token=None,
            )
            session.commit()
            assert created
            self.id = participant.id

    def act(self, action: Action | None = None, *, background: bool = False, **fields) -> dict:  # noqa: ANN003
        """``Turn.act``: ``action`` (None: read the state) then ``Turn.settle``, under both
        locks; ``background``: what the turn schedules is recorded in ``scheduled``."""
        self.resources.background = self if background else None
        with self.sessions() as session:
            return turn.Turn.act(session, self.id, self.resources, action, **fields)

    def schedule(self, participant_id: str, *, urgent: bool) -> None:
        """The background planner's ``schedule``, recorded."""
        self.scheduled.append((participant_id, urgent))

    def to_learning(self) -> dict:
        self.act(flow.consent, agree=True)
        self.act(flow.advance, choice=None, rt_ms=None)
        return self.act(flow.advance, choice="A", rt_ms=9)

    def answer(self, state: dict, choice: str = "A", **kw: object) -> dict:
        step = state["step"]
        assert step["kind"] == "subquery", step
        return self.act(
            flow.answer,
            query_index=step["query_index"],
            subquery=step["subquery"],
            choice=choice,
            rt_ms=100,
            replays=0,
            events=None,
            **kw,
        )

    def count(self, model) -> int:  # noqa: ANN001
        with self.sessions() as session:
            stmt = select(func.count()).where(model.participant_id == self.id)
            return int(session.scalar(stmt))


def test_a_turn_stores_the_posterior_and_the_next_query_without_http(make_env):
    env = make_env(n_queries=2, n_ratings=0)
    run = Runner(env)
    state = run.to_learning()
    assert state["phase"] == "learning" and state["step"]["query_index"] == 0
    assert run.count(PosteriorSnapshot) == 1 and run.count(QuerySelection) == 1
    state = run.answer(state)
    assert state["step"]["subquery"] == 2 and run.count(PosteriorSnapshot) == 1
    state = run.answer(state, "B")  # ends query 0: update + selection of query 1
    assert state["step"]["query_index"] == 1
    assert run.count(PosteriorSnapshot) == 2 and run.count(QuerySelection) == 2
    state = run.answer(run.answer(state))
    assert state["phase"] == "done" and state["step"]["completion_code"]
    assert run.count(PosteriorSnapshot) == 3 and run.count(QuerySelection) == 2


def test_the_answer_is_committed_before_any_posterior_work(make_env, monkeypatch):
    env = make_env(n_queries=2, n_ratings=0)
    run = Runner(env)
    state = run.answer(run.to_learning())
    seen: list[int] = []
    real = steps.compute

    def compute(*, work, resources):  # noqa: ANN001, ANN202
        with run.sessions() as other:  # another connection sees the committed answer
            answered = select(func.count()).where(
                Row.participant_id == run.id, Row.choice.isnot(None)
            )
            seen.append(int(other.scalar(answered)))
        return real(work=work, resources=resources)

    monkeypatch.setattr(steps, "compute", compute)
    run.answer(state)
    assert seen == [2]  # both sub-queries of query 0, before the update ran


def test_a_failed_computation_leaves_the_answer_and_the_next_turn_does_the_work(
    make_env, monkeypatch
):
    env = make_env(n_queries=2, n_ratings=0)
    run = Runner(env)
    state = run.answer(run.to_learning())
    real = steps.compute
    monkeypatch.setattr(steps, "compute", lambda **_: (_ for _ in ()).throw(RuntimeError("x")))
    with pytest.raises(RuntimeError):
        run.answer(state)
    assert run.count(PosteriorSnapshot) == 1  # the update is still due
    monkeypatch.setattr(steps, "compute", real)
    state = run.act()  # what GET /state does
    assert state["step"]["query_index"] == 1 and run.count(PosteriorSnapshot) == 2


def test_the_turn_plans_the_item_needed_now_and_the_background_the_one_ahead(make_env):
    env = make_env(n_queries=1, n_ratings=2)
    run = Runner(env)
    state = run.answer(run.to_learning(), background=True)
    state = run.answer(state, background=True)  # learning ends: item 0 planned in this turn
    assert state["step"]["kind"] == "rating" and state["step"]["item_index"] == 0
    assert run.scheduled == [(run.id, False)] and run.count(RatingItem) == 1  # item 1: ahead
    prepare = dict(sessions=run.sessions, resources=run.resources, hold=run.resources.locks.hold)
    assert turn.prepare_rating_item(**prepare, participant_id=run.id) is False  # the one ahead
    assert turn.prepare_rating_item(**prepare, participant_id=run.id) is None  # nothing due
    assert turn.prepare_rating_item(**prepare, participant_id="nobody") is None
    assert run.count(RatingItem) == 2
    state = run.act(background=True)
    assert state["step"]["kind"] == "rating" and state["step"]["item_index"] == 0


def test_a_failed_plan_says_preparing_and_is_scheduled_urgent(make_env, monkeypatch):
    env = make_env(n_queries=1, n_ratings=1)
    run = Runner(env)
    state = run.answer(run.to_learning(), background=True)
    real = steps.compute

    def compute(*, work, resources):  # noqa: ANN001, ANN202
        if isinstance(work, steps.RatingWork):
            raise RuntimeError("planner crashed (test)")
        return real(work=work, resources=resources)

    monkeypatch.setattr(steps, "compute", compute)
    state = run.answer(state, background=True)  # the answer is kept; the item is still due
    assert state["step"]["kind"] == "preparing" and run.scheduled == [(run.id, True)]
    assert run.count(RatingItem) == 0
    monkeypatch.setattr(steps, "compute", real)
    state = run.act()  # what GET /state does
    assert state["step"]["kind"] == "rating" and run.count(RatingItem) == 1


def test_one_turn_parses_the_configuration_once(make_env, monkeypatch):
    env = make_env(n_queries=2, n_ratings=0)
    run = Runner(env)
    state = run.answer(run.to_learning())
    calls = []
    real = turn.participant_config
    monkeypatch.setattr(turn, "participant_config", lambda p: calls.append(p.id) or real(p))
    monkeypatch.setattr(steps, "participant_config", lambda p: pytest.fail("parsed again"))
    run.answer(state)  # pending, update + selection, apply, the follow-up check: one parse
    assert calls == [run.id]


def test_one_answer_request_parses_the_configuration_once(make_env, monkeypatch):
    """``POST /participant/answers`` (authentication, the time limit, the answer, the update
    and selection, the follow-up check, the state) parses the configuration once."""
    env = make_env(n_queries=2, n_ratings=0, max_minutes=60)
    assert env.app.state.resources.background is None  # no other thread parses meanwhile
    p = Participant(env.client(), "parse-once")
    step = p.to_learning()["step"]
    calls, real = [], StudyConfig.from_json.__func__
    monkeypatch.setattr(
        StudyConfig, "from_json", classmethod(lambda cls, data: calls.append(1) or real(cls, data))
    )
    body = {"query_index": step["query_index"], "subquery": step["subquery"], "choice": "A"}
    state = p.ok("answers", {**body, "rt_ms": 900})
    assert state["step"]["kind"] == "subquery" and state["step"]["subquery"] == 2
    assert calls == [1]
    p.ok("answers", {**body, "subquery": 2, "rt_ms": 900})  # the query's last: an update
    assert calls == [1, 1]
