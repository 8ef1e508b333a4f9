"""Concurrency: two tabs of one participant, resends, and participants not waiting for each
other's numerical work. Deterministic: threads meet at events, never at timings."""

from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np
from sqlalchemy import select

from app.study.config import StudyConfig
from app.study.db import make_sessionmaker
from app.study.learning import snapshots
from app.study.models import PosteriorSnapshot, QuerySelection, ShownSubquery, Study
from tests.web.helpers import Participant, answer_body

S = StudyConfig(query_db="unused").subqueries
WAIT_S = 60  # an upper bound for a thread to reach a point; never expected to elapse


def run(fn, *args) -> tuple[threading.Thread, dict]:  # noqa: ANN001
    """Start ``fn(*args)`` in a thread; its response lands in the returned dict."""
    out: dict = {}

    def target() -> None:
        out["response"] = fn(*args)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, out


def rows(env, model, participant_id: str) -> list:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        stmt = select(model).where(model.participant_id == participant_id)
        return list(session.scalars(stmt))


def to_last_subquery(p: Participant) -> dict:
    """Answer sub-queries of query 0 until its last one is current; return that step."""
    step = p.to_learning()["step"]
    for _ in range(S - 1):
        step = p.ok("answers", answer_body(step))["step"]
    assert step["kind"] == "subquery" and step["subquery"] == S, step
    return step


def test_two_tabs_answering_at_once_apply_one_answer(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "two-tabs")
    step = p.to_learning()["step"]
    tabs = [env.client(), env.client()]
    barrier = threading.Barrier(2)

    def send(client, choice: str):  # noqa: ANN001, ANN202
        barrier.wait(WAIT_S)
        return client.post(
            "/api/v1/participant/answers", json=answer_body(step, choice), headers=p.headers
        )

    same = [run(send, tab, "A") for tab in tabs]
    for thread, _ in same:
        thread.join(WAIT_S)
    responses = [out["response"] for _, out in same]
    assert all(r.status_code in (200, 409) for r in responses)
    states = [r.json() for r in responses if r.status_code == 200]
    assert states and all(s == states[0] for s in states)
    answered = [r for r in rows(env, ShownSubquery, p.id) if r.choice is not None]
    assert [(r.query_index, r.subquery, r.choice) for r in answered] == [(0, 1, "A")]

    # the next sub-query from two tabs with different choices: one wins, the other is a 409
    step = states[0]["step"]
    barrier.reset()
    differ = [run(send, tab, choice) for tab, choice in zip(tabs, "AB", strict=True)]
    for thread, _ in differ:
        thread.join(WAIT_S)
    codes = sorted(out["response"].status_code for _, out in differ)
    assert codes == [200, 409]
    winner = next(
        c for (_, out), c in zip(differ, "AB", strict=True) if out["response"].status_code == 200
    )
    row = next(
        r
        for r in rows(env, ShownSubquery, p.id)
        if r.subquery == step["subquery"] and r.query_index == step["query_index"]
    )
    assert row.choice == winner
    assert len(rows(env, QuerySelection, p.id)) == 2  # the first query's and the next one's


def test_a_resend_after_a_timeout_is_applied_once(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "resend")
    step = to_last_subquery(p)
    first = p.ok("answers", answer_body(step))
    again = p.ok("answers", answer_body(step))  # the browser did not see the first response
    assert again == first
    answered = [r for r in rows(env, ShownSubquery, p.id) if r.choice is not None]
    assert len(answered) == S
    assert len(rows(env, QuerySelection, p.id)) == 2
    assert [s.iteration for s in rows(env, PosteriorSnapshot, p.id)] == [0, 1]


class BlockedSelection:
    """Wraps ``LearningRuntime.select``: a non-shared selection (a query-ending answer's) announces
    itself and waits until released; counts how many run at once."""

    def __init__(self, resources) -> None:  # noqa: ANN001
        self.inner = resources.select
        self.entered, self.release = threading.Event(), threading.Event()
        self.guard, self.running, self.most = threading.Lock(), 0, 0
        resources.select = self

    def __call__(self, *args, shared: bool = False, **kw):  # noqa: ANN002, ANN003, ANN204
        if shared:
            return self.inner(*args, shared=shared, **kw)
        with self.guard:
            self.running += 1
            self.most = max(self.most, self.running)
        self.entered.set()
        try:
            assert self.release.wait(WAIT_S)
            return self.inner(*args, shared=shared, **kw)
        finally:
            with self.guard:
                self.running -= 1


def test_other_participants_do_not_wait_for_a_participants_selection(env) -> None:  # noqa: ANN001
    a, b = Participant(env.client(), "a"), Participant(env.client(), "b")
    a_step = to_last_subquery(a)
    b_step = b.to_learning()["step"]
    blocked = BlockedSelection(env.app.state.resources)
    done: list[str] = []
    thread, out = run(lambda: (a.post("answers", answer_body(a_step)), done.append("a"))[0])
    try:
        assert blocked.entered.wait(WAIT_S)  # A's update is computing (and stays there)
        b_next = b.ok("answers", answer_body(b_step))  # B's answer that does not end a query
        assert b_next["step"]["subquery"] == 2
        assert b.state() == b_next
        done.append("b")
        assert thread.is_alive() and done == ["b"]  # B finished while A was still computing
    finally:
        blocked.release.set()
        thread.join(WAIT_S)
    assert out["response"].status_code == 200 and done == ["b", "a"]
    assert out["response"].json()["step"]["query_index"] == 1


def test_one_participants_posterior_updates_are_serialised(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "serial")
    step = to_last_subquery(p)
    blocked = BlockedSelection(env.app.state.resources)
    locks = env.app.state.resources.locks
    hold, arrived = locks.hold, threading.Event()
    calls = []

    @contextmanager
    def hold_and_tell(participant_id: str):  # noqa: ANN202
        calls.append(participant_id)
        if len(calls) > 1:
            arrived.set()  # the second request reached the participant's lock
        with hold(participant_id):
            yield

    locks.hold = hold_and_tell
    answer, answer_out = run(p.post, "answers", answer_body(step))
    try:
        assert blocked.entered.wait(WAIT_S)
        reload, reload_out = run(p.get)  # a reload while the update is computing
        assert arrived.wait(WAIT_S)
    finally:
        blocked.release.set()
        answer.join(WAIT_S)
    reload.join(WAIT_S)
    assert answer_out["response"].status_code == reload_out["response"].status_code == 200
    assert reload_out["response"].json() == answer_out["response"].json()
    assert blocked.most == 1  # one update at a time, and only one for this query
    assert [s.iteration for s in rows(env, PosteriorSnapshot, p.id)] == [0, 1]
    assert [s.query_index for s in rows(env, QuerySelection, p.id)] == [0, 1]
    assert len(rows(env, ShownSubquery, p.id)) == S + 1


def test_the_shared_prior_is_scored_once_and_selects_as_a_fresh_selection(env) -> None:  # noqa: ANN001
    a, b = Participant(env.client(), "prior-a"), Participant(env.client(), "prior-b")
    a.to_learning()
    b.to_learning()
    snaps = [rows(env, PosteriorSnapshot, p.id)[0] for p in (a, b)]
    assert snaps[0].samples == snaps[1].samples and snaps[0].weights == snaps[1].weights
    resources = env.app.state.resources
    config = StudyConfig.from_json(rows_config(env))
    samples, weights = snapshots.samples_of(snaps[0])
    theta, exclude = samples.astype(float), [config.practice_query, config.example_query]
    selector = resources.selector(config)  # pool 1: the best of the cached scores
    cached = selector.select(theta, weights, exclude=exclude, rng=rng(), shared=True)
    fresh = resources.select(config, theta, weights, exclude=exclude, rng=rng())
    assert (cached.index, cached.score) == (fresh.index, fresh.score)
    assert len(resources.selector(config).scores) == 1  # scored at start-up, reused since
    # each participant's first query is drawn among the pool's best of these shared scores
    key = -np.where(np.isnan(cached.scores), -np.inf, cached.scores)
    best = set(np.argsort(key, kind="stable")[: config.first_query_pool].tolist())
    for p in (a, b):
        first = rows(env, QuerySelection, p.id)[0]
        assert first.db_query in best
        assert first.score == cached.scores[first.db_query]


def rng():  # noqa: ANN201
    return np.random.default_rng(0)


def rows_config(env) -> dict:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        return session.scalars(select(Study.config)).one()
