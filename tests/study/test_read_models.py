"""The dashboard, participant detail and analysis read models on a finished dry run, called as
services (no page, no JSON): what the admin pages and their ``.json`` twins are built from."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from app.study import studies
from app.study.config import participant_config
from app.study.db import make_sessionmaker
from app.study.learning import snapshots
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, PosteriorSnapshot
from app.study.research import analysis, dashboard
from tests.web.helpers import SLUG, dry_run

N_PARTICIPANTS, N_QUERIES = 2, 2


@pytest.fixture
def finished(make_env):  # noqa: ANN001, ANN201
    """A study after a dry run of two oracle participants (N = 2, one rating item each)."""
    env = make_env(n_queries=N_QUERIES, n_ratings=1)
    dry_run(env, n=N_PARTICIPANTS)
    resources = LearningRuntime()
    with make_sessionmaker(env.engine)() as session:
        yield session, studies.get_or_raise(session=session, slug=SLUG), resources
    resources.close()


def test_the_dashboard_counts_the_finished_simulated_participants(finished):
    session, study, _ = finished
    board = dashboard.study_dashboard(session=session, study=study)
    assert board["study"]["slug"] == SLUG
    assert board["real"]["total"] == 0  # kept apart
    simulated = board["simulated"]
    assert simulated["total"] == N_PARTICIPANTS
    assert simulated["counts"]["completed"] == N_PARTICIPANTS
    assert simulated["median_seconds_per_query"] is not None


def test_participant_detail_shows_every_posterior_and_the_ratings(finished):
    session, _, resources = finished
    participant = session.scalars(select(Participant).order_by(Participant.created_at)).first()
    detail = dashboard.participant_detail(
        session=session, participant=participant, resources=resources
    )
    assert detail["iterations"] == list(range(N_QUERIES + 1))
    assert detail["iteration"] == N_QUERIES
    assert [m["iteration"] for m in detail["posterior_means"]] == detail["iterations"]
    assert len(detail["answers"]) == N_QUERIES * 2
    assert len(detail["ratings"]) == 5  # one item: its five clips, each rated
    assert {r["item_index"] for r in detail["ratings"]} == {0}
    last = session.scalars(
        select(PosteriorSnapshot).where(
            PosteriorSnapshot.participant_id == participant.id,
            PosteriorSnapshot.iteration == N_QUERIES,
        )
    ).one()
    spec = participant_config(participant).model_spec()
    named = snapshots.named(last, spec)  # the modes in the reported naming
    w1 = detail["posterior_means"][-1]["w1"]
    assert np.allclose(w1, np.round(named.mean()[: len(w1)], 4))
    assert detail["naming_certainty"][-1] == {"iteration": N_QUERIES, "certainty": named.certainty}
    early = dashboard.participant_detail(
        session=session, participant=participant, resources=resources, iteration=0
    )
    assert early["iteration"] == 0 and early["marginals"]


def test_the_analysis_of_simulated_participants_uses_their_final_posteriors(finished):
    session, study, resources = finished
    real_only = analysis.study_analysis(session=session, study=study, resources=resources)
    with_sims = analysis.study_analysis(
        session=session, study=study, resources=resources, include_simulated=True
    )
    ids, weights = analysis.final_reward_weights(
        session=session,
        study=study,
        participants=analysis.study_participants(
            session=session, study=study, include_simulated=True
        ),
    )
    assert len(ids) == N_PARTICIPANTS and weights.shape == (N_PARTICIPANTS, 2, 5)
    assert set(real_only) == set(with_sims)  # the same read model, whoever is in it
