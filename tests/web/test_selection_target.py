"""The selection target setting (``selection_target``) reaches the server's selection: a
participant's second query is the one the core's selector with that target picks on their
stored posterior, with the participant's selection stream; conditions may set their own."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from app.core.acquisition import AlphaTargeting, QuerySelector
from app.study import seeds
from app.study.config import StudyConfig, participant_config
from app.study.db import make_sessionmaker
from app.study.learning import snapshots, steps
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, PosteriorSnapshot
from tests.web.helpers import answering


@pytest.mark.parametrize("target", ["alpha", "naming"])
def test_the_second_query_is_the_targeted_selectors_choice(make_env, target):  # noqa: ANN001
    env = make_env(n_queries=3, selection_target=target, naming_weight=7, screen_particles=0)
    answering(env, "pid-t", "AB")
    with make_sessionmaker(env.engine)() as session:
        [p] = session.scalars(select(Participant)).all()
        config = participant_config(p)
        snap = session.scalars(
            select(PosteriorSnapshot).where(
                PosteriorSnapshot.participant_id == p.id, PosteriorSnapshot.iteration == 1
            )
        ).one()
        chosen = steps.selections(session=session, participant_id=p.id)
        samples, weights = snapshots.samples_of(snap)
        seed, exclude = p.seed, steps.exclude_of(config, [chosen[0].db_query])
    resources = LearningRuntime()
    try:
        features = resources.query_db(config).features
    finally:
        resources.close()
    targeting = AlphaTargeting(target, naming_weight=7.0)
    selector = QuerySelector(features, config.model_spec(), targeting=targeting)
    rng = seeds.participant_rng(seed, seeds.PURPOSE_SELECT, 1)
    expected = selector.select(samples.astype(float), weights, exclude=exclude, rng=rng)
    assert chosen[1].db_query == expected.index
    assert chosen[1].score == pytest.approx(expected.score, rel=1e-6)
    if selector.last_target != "all":  # aimed: its score is not I(answer; θ)'s
        plain = QuerySelector(features, config.model_spec()).scores(samples.astype(float), weights)
        assert not np.isclose(chosen[1].score, plain[expected.index], rtol=1e-6)


def test_stored_configurations_keep_the_papers_target_and_conditions_set_their_own():
    stored = StudyConfig.from_json({"samples": 200, "n_queries": 4})  # saved before the setting
    assert stored.selection_target == "all" and stored.targeting().target == "all"
    assert stored.targeting().naming_weight == float(stored.naming_weight)
    config = StudyConfig(conditions=[{"name": "a", "selection_target": "auto"}]).validate()
    assert config.for_condition("a").targeting().target == "auto"
    assert config.for_condition(None).targeting().target == config.selection_target
