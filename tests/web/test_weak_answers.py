"""The answer "about the same" (study setting ``weak_answers``, issue 29): offered, stored,
continued from the seed, learned from by its likelihood, exported; refused where not offered."""

from __future__ import annotations

import numpy as np
from sqlalchemy import select

from app.study import seeds
from app.study.config import StudyConfig
from app.study.db import make_sessionmaker
from app.study.learning import answered_queries
from app.study.learning import posterior as post
from app.study.learning.runtime import LearningRuntime
from app.study.learning.snapshots import samples_of
from app.study.models import Participant as ParticipantRow
from app.study.models import PosteriorSnapshot, ShownSubquery, Study
from tests.web.helpers import ADMIN, SLUG, Participant, answer_body, dry_run


def shown(env, participant_id: str) -> list[ShownSubquery]:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        stmt = select(ShownSubquery).where(ShownSubquery.participant_id == participant_id)
        return list(session.scalars(stmt.order_by(ShownSubquery.id)))


def export_rows(env, name: str) -> list[dict]:  # noqa: ANN001
    url = f"/api/v1/admin/studies/{SLUG}/export/{name}"
    response = env.client().get(url, headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def test_about_the_same_is_stored_continued_from_the_seed_and_learned_from(make_env):
    env = make_env(weak_answers="on", weak_threshold=60, n_queries=2, n_ratings=0)
    p = Participant(env.client())
    step = p.to_learning()["step"]
    assert step["kind"] == "subquery" and step["weak_answer"] is True
    state = p.ok("answers", answer_body(step, "S"))
    assert state["step"]["subquery"] == 2 and state["step"]["weak_answer"] is True
    state = p.ok("answers", answer_body(state["step"], "B"))
    state = p.ok("answers", answer_body(state["step"], "S"))
    state = p.ok("answers", answer_body(state["step"], "S"))
    assert state["phase"] != "learning"
    with make_sessionmaker(env.engine)() as session:
        seed = session.get_one(ParticipantRow, p.id).seed
        config = StudyConfig.from_json(session.scalars(select(Study)).one().config)
        answered = answered_queries(session=session, participant_id=p.id, s=2, seed=seed)
        stored = session.scalars(
            select(PosteriorSnapshot)
            .where(PosteriorSnapshot.participant_id == p.id)
            .order_by(PosteriorSnapshot.iteration)
        ).all()
    rows = shown(env, p.id)
    assert [r.choice for r in rows] == ["S", "B", "S", "S"]
    # after "S" the next sub-query follows the option drawn from the seed
    for first, second in ((rows[0], rows[1]), (rows[2], rows[3])):
        option = seeds.continued_option(seed, first.query_index, 1, "S")
        assert second.context_node == (first.node_a if option == "A" else first.node_b)
    # the learning data: "same" answers as codes 2 / 3 (continued with A / B)
    spec = config.model_spec()
    assert spec.weak and spec.weak_threshold == 0.6
    db = LearningRuntime().query_db(config)
    data = post.answer_data(spec, db, answered)
    assert data.weak.tolist() == [[True, False], [True, True]]
    assert data.answers[0, 0] == "AB".index(seeds.continued_option(seed, 0, 1, "S"))
    # the stored posterior is the one recomputed from the answers and the seed alone
    _, posterior = post.recompute(
        spec, db, seed, 200, answered, post.study_prior(spec, None, config.prior_bound),
        mode_jumps=True,
    )  # fmt: skip
    last = stored[-1]
    assert last.iteration == 2
    samples, _ = samples_of(last)
    np.testing.assert_allclose(samples, posterior.samples, rtol=1e-6, atol=1e-6)
    # exported with the option the query continued with
    exported = [r for r in export_rows(env, "subqueries.json") if r["participant_id"] == p.id]
    assert [r["choice"] for r in exported] == ["S", "B", "S", "S"]
    assert [r["choice_on_screen"] for r in exported][::2] == ["same", "same"]
    option = seeds.continued_option(seed, 0, 1, "S")
    node = rows[0].node_a if option == "A" else rows[0].node_b
    assert exported[0]["chosen_clip"] == f"{rows[0].db_query}:{node}"


def test_about_the_same_is_refused_where_the_study_does_not_offer_it(env):
    p = Participant(env.client())
    state = p.to_learning()
    assert "weak_answer" not in state["step"]
    before = env.counts()
    response = p.post("answers", answer_body(state["step"], "S"))
    assert response.status_code == 422 and "about the same" in response.json()["detail"]
    assert env.counts() == before and p.state() == state
    bad = p.post("answers", answer_body(state["step"], "C"))
    assert bad.status_code == 422 and env.counts() == before


def test_the_setting_is_checked_and_off_by_default(make_env):
    config = StudyConfig()
    assert config.weak_answers == "off" and config.lapse == 0
    assert not config.model_spec().weak and config.model_spec().lapse == 0.0
    lapsing = StudyConfig(lapse=10, weak_answers="on", weak_threshold=150).model_spec()
    assert lapsing.lapse == 0.1 and lapsing.weak_threshold == 1.5
    env = make_env()
    client = env.client()
    for change, field in (({"weak_answers": "maybe"}, "weak_answers"), ({"lapse": 80}, "lapse")):
        response = client.patch(
            f"/api/v1/admin/studies/{SLUG}", json={"config": change}, headers=ADMIN
        )
        assert response.status_code == 422, response.text
        assert field in response.text


def test_a_dry_run_answers_about_the_same_when_the_study_offers_it(make_env):
    env = make_env(weak_answers="on", weak_threshold=500, n_queries=3, n_ratings=0)
    report = dry_run(env, n=1, user="noisy", seed=3)
    choices = [r.choice for r in shown(env, report.participant_ids[0])]
    assert len(choices) == 6 and "S" in choices and set(choices) <= {"A", "B", "S"}


def test_the_continuation_after_about_the_same_is_a_fair_draw_of_the_seed():
    assert (
        seeds.continued_option(7, 0, 1, "A") == "A" and seeds.continued_option(7, 0, 1, "B") == "B"
    )
    draws = [seeds.continued_option(seed, 3, 1, "S") for seed in range(2000)]
    assert draws == [seeds.continued_option(seed, 3, 1, "S") for seed in range(2000)]
    assert abs(draws.count("A") / 2000 - 0.5) < 4 * 0.5 / np.sqrt(2000)
    other = [seeds.continued_option(seed, 3, 2, "S") for seed in range(2000)]
    assert other != draws  # each sub-query draws its own


def test_a_condition_can_offer_about_the_same():
    config = StudyConfig(conditions=[{"name": "weak", "weak_answers": "on"}, {"name": "plain"}])
    assert config.for_condition("weak").model_spec().weak
    assert not config.for_condition("plain").model_spec().weak
