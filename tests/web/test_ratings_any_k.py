"""Rating items for any number of modes k (issue 16 item 3): k + k + 1 continuations of the
learned ŵ_1 … ŵ_k (or a ``rating_modes`` subset), the paper's five for k = 2, planned with the
real planner and checked (issue 27 item 1: ``app.driving.rating``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from sqlalchemy.orm import Session

from app.driving.quality import RATING_CHECKS, rating_clip_ok
from app.driving.rating import HELD_FEATURES, plan_rating_item, unit_scale
from app.study import learning, seeds, studies
from app.study.config import StudyConfig, config_of, participant_config
from app.study.errors import BadInputError
from app.study.learning import posterior as post
from app.study.learning import steps
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant as ParticipantRow
from tests.web.helpers import ADMIN, Participant, logged_in

COLUMNS = ("item_index", "db_query", "demo_clip", "clips", "variants")
FEATURES = ("road_boundary", "speed", "lane_centre", "proximity", "heading")


def final_work(env, participant_id: str, item_index: int = 0, **changes) -> learning.RatingWork:  # noqa: ANN001
    """The RatingWork of item ``item_index`` after the participant's last query."""
    with Session(env.engine) as session:
        participant = session.get_one(ParticipantRow, participant_id)
        config = replace(participant_config(participant), **changes)
        final = learning.snapshot_row(
            session=session, participant_id=participant_id, iteration=config.n_queries
        )
        row = learning.SnapshotRow(**{c: getattr(final, c) for c in learning.SNAPSHOT_COLUMNS})
        return learning.RatingWork(
            participant_id, participant.seed, config, item_index, row, [0, 1]
        )


def learned(env) -> Participant:  # noqa: ANN001
    """A participant through the study's N = 1 query (no rating items)."""
    p = Participant(env.client())
    p.to_learning()
    for _ in range(env_subqueries(env)):
        state = p.answer_current("A")
    assert state["phase"] == "done", state
    return p


def env_subqueries(env) -> int:  # noqa: ANN001
    return 2  # the test query database's s


def test_a_k2_item_is_the_papers_five_as_the_driving_world_plans_it(make_env):
    """The stored item is ``app.driving.rating.plan_rating_item`` of the unit-scaled ŵ from
    the participant's rating stream, shuffled: the five variants, ŵ_1 and ŵ_2 as learned,
    each clip the plan of its own variant, every plan passing the checks, and the record of
    what planning did stored with it."""
    env = make_env(n_queries=1, n_ratings=0)
    work = final_work(env, learned(env).id)
    resources = LearningRuntime()
    item = steps.plan_rating_item(work, resources)
    db = resources.query_db(work.config)
    w_hat = unit_scale(post.mean_reward_weights(work.config.model_spec(), work.final))
    rng = seeds.participant_rng(work.seed, seeds.PURPOSE_RATING, work.item_index)
    allowed = np.setdiff1d(np.arange(len(db)), work.exclude)
    restarts = work.config.planner_restarts
    expected = plan_rating_item(db, list(w_hat), rng, allowed=allowed, restarts=restarts)
    assert item.db_query == expected.db_query and item.planning == expected.record
    by_variant = {v["variant"]: v["w"] for v in item.variants.values()}
    assert sorted(by_variant) == ["random", "w1", "w1_perturbed", "w2", "w2_perturbed"]
    assert by_variant["w1"] == pytest.approx(w_hat[0]) and by_variant["w2"] == pytest.approx(
        w_hat[1]
    )
    for clip in item.clips:
        name = item.variants[clip["id"]]["variant"]
        assert by_variant[name] == pytest.approx(expected.weights[name])
        assert clip == {"id": clip["id"], **expected.plans[name].clip()}
    for plan in expected.plans.values():
        assert rating_clip_ok(plan.states, plan.env_states)
    assert item.planning["checks"] == list(RATING_CHECKS) and item.planning["attempts"]


def test_a_k3_item_has_seven_continuations_of_the_learned_modes(make_env):
    env = make_env(n_queries=1, n_ratings=0, modes=3, transition_prior="band")
    work = final_work(env, learned(env).id)
    item = steps.plan_rating_item(work, LearningRuntime())
    by_variant = {v["variant"]: np.array(v["w"]) for v in item.variants.values()}
    assert sorted(by_variant) == sorted(
        ["w1", "w2", "w3", "w1_perturbed", "w2_perturbed", "w3_perturbed", "random"]
    )
    assert len(item.clips) == 7 and len({c["id"] for c in item.clips}) == 7
    w_hat = unit_scale(post.mean_reward_weights(work.config.model_spec(), work.final))
    held = [FEATURES.index(name) for name in HELD_FEATURES]
    for j in range(3):
        assert by_variant[f"w{j + 1}"] == pytest.approx(w_hat[j])
        perturbed = by_variant[f"w{j + 1}_perturbed"]
        assert perturbed[held] == pytest.approx(w_hat[j][held])
        assert not np.allclose(perturbed, w_hat[j])
    again = steps.plan_rating_item(work, LearningRuntime())  # replayable from the seed
    assert again.variants == item.variants and again.clips == item.clips


def test_a_subset_of_modes_per_item_covers_the_modes_in_turn(make_env):
    env = make_env(n_queries=1, n_ratings=0, modes=3, transition_prior="band")
    p = learned(env)
    seen = []
    for index in range(3):
        work = final_work(env, p.id, index, rating_modes=1, n_ratings=3)
        item = steps.plan_rating_item(work, LearningRuntime())
        names = sorted(v["variant"] for v in item.variants.values())
        assert len(item.clips) == 3 and names[0] == "random"
        (mode,) = {name[1] for name in names[1:]}
        assert names[1:] == [f"w{mode}", f"w{mode}_perturbed"]
        seen.append(int(mode))
    assert sorted(seen) == [1, 2, 3]  # three items of one mode each: every mode once


def test_rating_item_modes_is_balanced_seeded_and_none_for_all():
    config = StudyConfig(modes=4, rating_modes=2, n_ratings=4)
    items = [steps.rating_item_modes(config, 17, i) for i in range(4)]
    assert all(len(m) == 2 and m == sorted(m) for m in items)
    assert sorted(sum(items[:2], [])) == [0, 1, 2, 3]  # two items: each mode once
    assert items == [steps.rating_item_modes(config, 17, i) for i in range(4)]
    others = [[steps.rating_item_modes(config, seed, 0) for seed in range(20)]]
    assert len({tuple(m) for m in others[0]}) > 1  # the order is the participant's
    assert steps.rating_item_modes(replace(config, rating_modes=0), 17, 0) is None
    assert steps.rating_item_modes(replace(config, rating_modes=4), 17, 0) is None


@pytest.mark.parametrize("modes", [1, 3, 6])
def test_rating_items_are_allowed_for_any_k(modes):
    StudyConfig(modes=modes, n_ratings=3).validate()
    StudyConfig(modes=modes, n_ratings=3, rating_modes=modes).validate()


def test_rating_modes_above_k_names_the_field():
    with pytest.raises(BadInputError) as caught:
        StudyConfig(modes=3, rating_modes=4).validate()
    assert caught.value.field == "rating_modes" and "k = 3" in caught.value.detail


def test_a_k3_band_study_runs_through_ratings_and_the_analysis(make_env):
    """k = 3, s = 2, band G with the real planner: every clip of the item rated, then the
    analysis has the five kinds (ŵ1 … ŵ3, perturbed, random) and the pooled three."""
    env = make_env(n_queries=1, n_ratings=1, modes=3, transition_prior="band")
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    state = p.answer_current("B")
    assert state["phase"] == "rating" and len(state["step"]["clips"]) == 7, state
    assert p.rate_current(6)["phase"] == "done"
    admin = logged_in(env)
    analysis = admin.get("/admin/studies/test/analysis.json")
    assert analysis.status_code == 200, analysis.text
    ratings = analysis.json()["ratings"]
    assert ratings["kinds"] == ["ŵ1", "ŵ2", "ŵ3", "perturbed", "random"]
    assert ratings["n"] == 1 and all(r["mean"] == 6 for r in ratings["distribution"])
    assert analysis.json()["pooled_ratings"]["kinds"] == ["ŵ", "perturbed", "random"]
    page = admin.get("/admin/studies/test/analysis")
    assert page.status_code == 200 and "ŵ3" in page.text and 'data-test="pooled"' in page.text


def test_the_study_form_creates_a_k3_study_with_rating_items(make_env, query_db_path):
    from app.web.admin import forms

    env = make_env()
    admin = logged_in(env)
    page = admin.get("/admin/studies/new")
    assert page.status_code == 200 and 'name="rating_modes"' in page.text
    assert "need k = 2" not in page.text
    csrf = page.text.split('name="csrf_token" value="', 1)[1].split('"', 1)[0]
    form = {k: v for k, v in forms.form_values(None).items() if v != ""}
    form.update(
        slug="k3", name="k = 3", modes="3", transition_prior="band", n_ratings="2",
        rating_modes="2", samples="200", query_db=str(query_db_path), csrf_token=csrf,
    )  # fmt: skip
    created = admin.post("/admin/studies", data=form, follow_redirects=False)
    assert created.status_code == 303, created.text
    with Session(env.engine) as session:
        config = config_of(studies.get(session=session, slug="k3"))
    assert (config.modes, config.n_ratings, config.rating_modes) == (3, 2, 2)
    form.update(slug="k3b", rating_modes="4")
    refused = admin.post("/admin/studies", data=form, follow_redirects=False)
    assert refused.status_code == 422 and "at most k = 3" in refused.text


def test_the_ratings_export_says_what_planning_did(make_env):
    """Every rating row carries its item's planning time and record (issue 27 item 1): whether
    every clip passed, how many vectors were redrawn, how many demos were tried."""
    import json

    from app.study.models import RatingItem

    env = make_env(n_queries=1, n_ratings=1)
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    p.answer_current("B")
    assert p.rate_current(5)["phase"] == "done"
    url = "/api/v1/admin/studies/test/export/ratings.json"
    rows = json.loads(env.client().get(url, headers=ADMIN).text)
    with Session(env.engine) as session:
        (item,) = session.query(RatingItem).all()
        record, seconds = item.planning, item.seconds
    redraws = sum(sum(a["redrawn"].values()) for a in record["attempts"])
    assert len(rows) == 5
    for row in rows:
        assert row["item_passed"] is record["passed"] and row["item_redraws"] == redraws
        assert row["item_demos"] == len(record["attempts"]) and row["planning_seconds"] == seconds
