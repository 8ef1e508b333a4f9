"""Between-subject conditions: balanced assignment counting completed and active participants;
the condition's overrides reach the learning loop; the jump-start prior from earlier posteriors."""

from __future__ import annotations

from collections import Counter
from datetime import timedelta

import numpy as np
from sqlalchemy import select, update

from app.study.db import make_sessionmaker, transaction
from app.study.models import Participant as ParticipantRow
from app.study.models import QuerySelection, Study, utcnow
from app.study.session import conditions
from tests.web.helpers import ADMIN, SLUG, Participant

ARMS = [
    {"name": "active", "acquisition": "information"},
    {"name": "random", "acquisition": "random", "n_queries": 1},
]


def assigned(env) -> dict[str, str]:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        return dict(session.execute(select(ParticipantRow.id, ParticipantRow.condition)).all())


def test_assignment_is_balanced(make_env) -> None:  # noqa: ANN001
    env = make_env(conditions=ARMS)
    for _ in range(10):
        Participant(env.client())
    assert Counter(assigned(env).values()) == {"active": 5, "random": 5}


def test_abandoned_and_declined_arrivals_do_not_count(make_env) -> None:  # noqa: ANN001
    env = make_env(conditions=ARMS)
    people = [Participant(env.client()) for _ in range(4)]
    by_id = assigned(env)
    active = [p for p in people if by_id[p.id] == "active"]
    random_arm = [p for p in people if by_id[p.id] == "random"]
    active[0].ok("consent", {"agree": False})  # declined: not counted
    stale = utcnow() - timedelta(hours=1)
    with transaction(make_sessionmaker(env.engine)) as session:
        # the other "active" one abandoned; a "random" one completed long ago (still counted)
        session.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == active[1].id)
            .values(last_seen_at=stale)
        )
        session.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == random_arm[0].id)
            .values(phase="done", last_seen_at=stale)
        )
    with make_sessionmaker(env.engine)() as session:
        study = session.scalars(select(Study)).one()
        counts = conditions.counted_per_condition(session=session, study=study)
        assert counts == {"active": 0, "random": 2}
    newcomers = [Participant(env.client()) for _ in range(2)]
    by_id = assigned(env)
    assert [by_id[p.id] for p in newcomers] == ["active", "active"]


def test_least_filled_breaks_ties_at_random() -> None:
    rng = np.random.default_rng(0)
    picks = Counter(conditions.least_filled({"a": 1, "b": 1, "c": 2}, rng) for _ in range(200))
    assert set(picks) == {"a", "b"} and min(picks.values()) > 60


def test_condition_overrides_reach_the_learning_loop(make_env) -> None:  # noqa: ANN001
    env = make_env(conditions=ARMS, n_ratings=0)
    people = [Participant(env.client()) for _ in range(2)]
    by_id = assigned(env)
    for p in people:
        p.to_learning()
        p.answer_current()
        state = p.answer_current()
        expected_total = 1 if by_id[p.id] == "random" else 2
        assert state["progress"]["total"] == expected_total
        assert (state["phase"] == "done") == (by_id[p.id] == "random")
    with make_sessionmaker(env.engine)() as session:
        rows = session.execute(select(QuerySelection.participant_id, QuerySelection.acquisition))
        acquisitions = {by_id[pid]: acq for pid, acq in rows}
    assert acquisitions == {"active": "information", "random": "random"}


def test_prior_from_earlier_participants(env, query_db_path) -> None:  # noqa: ANN001
    earlier = Participant(env.client())
    earlier.to_learning()
    for _ in range(4):
        earlier.answer_current("A")
    body = {
        "slug": "jump",
        "name": "Jump-started",
        "config": {
            "query_db": str(query_db_path),
            "samples": 200,
            "n_ratings": 0,
            "prior_from": {"study": SLUG, "min_queries": 2},
        },
    }
    created = env.client().post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert created.status_code == 201, created.text
    prior = created.json()["config"]["prior"]
    assert prior["participants"] == [earlier.id]
    assert len(prior["mean"]) == 15 and len(prior["cov"]) == 15
    env.client().post("/api/v1/admin/studies/jump/open", headers=ADMIN)
    client = env.client()
    joined = client.post("/api/v1/studies/jump/participants", json={}).json()
    newcomer = Participant.__new__(Participant)
    newcomer.client, newcomer.id = client, joined["participant_id"]
    newcomer.headers = {"Authorization": f"Bearer {joined['token']}"}
    newcomer.to_learning()
    start = client.get(
        f"/api/v1/admin/participants/{newcomer.id}/posterior?iteration=0", headers=ADMIN
    ).json()
    # the draws as stored (the API's "mean" is of the modes in the reported naming)
    mean = np.asarray(start["weights"]) @ np.asarray(start["samples"])
    fitted = np.asarray(prior["mean"])
    se = np.sqrt(np.diag(np.asarray(prior["cov"])) / 200)  # of a mean of 200 draws
    assert np.all(np.abs(mean - fitted) < 5 * se + 0.02)  # drawn from the fitted Gaussian
    assert np.abs(fitted / se).max() > 8  # and that is not the uniform prior's mean ~0
