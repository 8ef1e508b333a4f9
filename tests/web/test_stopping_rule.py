"""The stopping rule of the learning phase (``stop_*`` settings, app.core.stopping) on the real
server and database: where it stops, what it stores, what the page is told, the exports, and
that a restart and a replay from the stored answers agree with what was stored."""

from __future__ import annotations

import warnings

import pytest
from sqlalchemy import select

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
    from fastapi.testclient import TestClient

from app.core.stopping import alpha_sd_max
from app.study.config import StudyConfig, participant_config
from app.study.db import make_sessionmaker
from app.study.errors import InvalidFieldsError
from app.study.learning import evidence as learning_evidence
from app.study.learning import snapshots, steps
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, PosteriorSnapshot
from app.web.app import create_app
from tests.web.helpers import ADMIN, SLUG, answering, dry_run, logged_in


def stored(env):  # noqa: ANN001, ANN201
    """The one participant of ``env``: (row, α sd after each stored iteration, selection
    scores by query index)."""
    with make_sessionmaker(env.engine)() as session:
        [p] = session.scalars(select(Participant)).all()
        spec = participant_config(p).model_spec()
        snaps = session.scalars(
            select(PosteriorSnapshot)
            .where(PosteriorSnapshot.participant_id == p.id)
            .order_by(PosteriorSnapshot.iteration)
        ).all()
        sds = [
            alpha_sd_max(*(a.astype(float) for a in snapshots.samples_of(s)), spec) for s in snaps
        ]
        chosen = steps.selections(session=session, participant_id=p.id)
        session.expunge(p)
    return p, sds, {c.query_index: c.score for c in chosen}


def test_the_alpha_rule_waits_for_the_minimum_and_the_participant_moves_on(make_env):  # noqa: ANN001
    """A threshold every posterior meets: learning ends at exactly the minimum (not before),
    with the reason stored, no query selected past it, the page told "at most N"; then the
    ratings and the code as usual; the exports and the participant page say why."""
    env = make_env(n_queries=5, n_ratings=1, stop_alpha_sd_hundredths=10_000, stop_min_queries=2)
    p = answering(env, "pid-stop")
    state = p.state()
    assert state["progress"] == {"done": 0, "total": 5, "at_most": True}
    p.answer_current("A")
    p.answer_current("B")
    assert p.state()["phase"] == "learning"  # one query answered: below the minimum
    p.answer_current("A")
    p.answer_current("A")
    state = p.state()
    assert state["phase"] == "rating" and state["progress"] == {"done": 0, "total": 1}
    row, sds, chosen = stored(env)
    assert (row.learning_queries, row.learning_stop) == (2, "alpha_sd")
    assert sorted(chosen) == [0, 1] and len(sds) == 3  # the prior and two updates
    with make_sessionmaker(env.engine)() as session:  # the evidence of the two answers
        evidence = learning_evidence.stored(session=session, participant_id=row.id)
        assert evidence is not None and evidence.iteration == 2
    p.rate_current(3)
    assert p.state()["phase"] == "done" and p.state()["step"]["completion_code"]
    client = env.client()
    url = f"/api/v1/admin/studies/{SLUG}/export"
    people = client.get(f"{url}/participants.json", headers=ADMIN).json()
    assert [(r["queries_answered"], r["learning_stop"]) for r in people] == [(2, "alpha_sd")]
    summary = client.get(f"{url}/summary.json", headers=ADMIN).json()
    assert [(r["posterior_iteration"], r["learning_stop"]) for r in summary] == [(2, "alpha_sd")]
    page = logged_in(env).get(f"/admin/participants/{row.id}").text
    assert 'data-test="learning-stop"' in page and "after 2 of at most 5 queries" in page


def test_a_study_without_the_rule_runs_to_n_and_says_so(make_env):  # noqa: ANN001
    env = make_env(n_queries=2, n_ratings=1)
    p = answering(env, "pid-full", "ABAB")
    assert p.state()["phase"] == "rating"
    row, _, chosen = stored(env)
    assert (row.learning_queries, row.learning_stop) == (2, None) and sorted(chosen) == [0, 1]
    assert "at_most" not in answering(env, "pid-other").state()["progress"]


def test_a_simulated_participant_stops_where_the_information_falls_below_the_threshold(
    make_env,  # noqa: ANN001
) -> None:
    """A dry-run (noisy) participant: every stored selection from the minimum on scored at
    least the threshold, the stop came before N, a restarted server reports the same stop,
    and a replay of the stopped step from the stored answers and seed (the posterior
    recomputed, no snapshot given) finds it again."""
    threshold, minimum, n = 0.6, 3, 10
    env = make_env(
        n_queries=n,
        n_ratings=1,
        stop_information_millinats=int(threshold * 1000),
        stop_min_queries=minimum,
    )
    report = dry_run(env, n=1, user="noisy", seed=4)
    row, _, chosen = stored(env)
    stop = row.learning_queries
    assert report.queries_used() == [stop] and f"(fewest {stop}, most {stop})" in report.table()
    assert row.learning_stop == "information" and minimum <= stop < n
    assert sorted(chosen) == list(range(stop))  # the query found worth too little: not asked
    assert all(chosen[i] >= threshold for i in range(minimum, stop))
    restarted = TestClient(create_app(env.app.state.settings))  # a new server, same data
    with restarted:
        url = f"/api/v1/admin/studies/{SLUG}/export/participants.json?simulated=true"
        [again] = restarted.get(url, headers=ADMIN).json()
    assert (again["queries_answered"], again["learning_stop"]) == (stop, "information")
    with make_sessionmaker(env.engine)() as session:
        p = session.get(Participant, row.id)
        assert p.phase == "done" and steps.pending_work(session=session, participant=p) is None
        config = participant_config(p)
        answered = steps.answered_queries(session=session, participant_id=p.id, s=2)
        asked = [c.db_query for c in steps.selections(session=session, participant_id=p.id)]
        exclude = steps.exclude_of(config, asked)
    work = steps.UpdateWork(row.id, row.seed, config, stop, answered, None, None, exclude)
    resources = LearningRuntime()
    try:
        replay = steps.compute_update(work, resources)  # the posterior rebuilt from the answers
    finally:
        resources.close()
    assert replay.stop == "information" and replay.selection is None


INFO, TARGET, MIN = "stop_information_millinats", "selection_target", "stop_min_queries"


@pytest.mark.parametrize(
    ("overrides", "field", "problem"),
    [
        ({"acquisition": "random", INFO: 100}, INFO, "information"),
        ({"acquisition": "volume", TARGET: "naming"}, TARGET, "information"),
        ({"n_queries": 5, "stop_alpha_sd_hundredths": 50, MIN: 6}, MIN, "at most"),
        ({TARGET: "sideways"}, TARGET, "must be one of"),
    ],
)
def test_unusable_stopping_and_target_settings_are_refused(overrides, field, problem):  # noqa: ANN001
    with pytest.raises(InvalidFieldsError) as caught:
        StudyConfig(**overrides).validate()
    assert any(e.field == field and problem in e.problem for e in caught.value.errors)
