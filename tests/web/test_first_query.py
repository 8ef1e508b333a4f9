"""Participants who share a prior do not all get the same first query (issue 10, item 7).

The prior is the same for every participant of a study, so its information-gain scores are
too; the first query is drawn with each participant's own selection RNG among the
``first_query_pool`` best, and its rank is stored with the selection.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import select

from app.study.config import StudyConfig
from app.study.db import make_sessionmaker
from app.study.learning import snapshots
from app.study.learning.selection import pick_from_pool
from app.study.models import Participant as ParticipantRow
from app.study.models import PosteriorSnapshot, QuerySelection, Study
from tests.web.helpers import Participant

POOL = 8


def _rows(env, model, participant_id: str) -> list:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        stmt = select(model).where(model.participant_id == participant_id)
        return list(session.scalars(stmt))


def _prior_scores(env, participant_id: str) -> tuple[StudyConfig, np.ndarray]:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        config = StudyConfig.from_json(session.scalars(select(Study.config)).one())
    snap = next(s for s in _rows(env, PosteriorSnapshot, participant_id) if s.iteration == 0)
    samples, weights = snapshots.samples_of(snap)
    scores = env.app.state.resources.selector(config).selector.scores(
        samples.astype(float), weights
    )
    return config, scores


def test_first_queries_are_drawn_from_the_best_under_the_prior(make_env) -> None:  # noqa: ANN001
    env = make_env(first_query_pool=POOL)
    people = [Participant(env.client(), f"first-{i}") for i in range(6)]
    for p in people:
        p.to_learning()
    firsts = [_rows(env, QuerySelection, p.id)[0] for p in people]
    config, scores = _prior_scores(env, people[0].id)
    allowed = np.ones(scores.size, dtype=bool)
    allowed[[config.practice_query, config.example_query]] = False
    best = np.argsort(-np.where(allowed, scores, -np.inf), kind="stable")[:POOL]
    for sel in firsts:
        assert sel.db_query in set(best.tolist())
        assert sel.rank == int(np.flatnonzero(best == sel.db_query)[0])
        assert sel.score == scores[sel.db_query]
    assert len({sel.db_query for sel in firsts}) >= 2  # 6 draws from 8 never all coincide here
    later = [s for p in people for s in _rows(env, QuerySelection, p.id) if s.query_index > 0]
    assert all(s.rank == 0 for s in later)  # after the first answers: the best query


def test_the_first_query_replays_from_the_participant_seed(make_env) -> None:  # noqa: ANN001
    env = make_env(first_query_pool=POOL)
    a, b = Participant(env.client(), "seed-a"), Participant(env.client(), "seed-b")
    with make_sessionmaker(env.engine)() as session, session.begin():
        seed = session.get(ParticipantRow, a.id).seed
        session.get(ParticipantRow, b.id).seed = seed
    a.to_learning()
    b.to_learning()
    first = [_rows(env, QuerySelection, p.id)[0] for p in (a, b)]
    assert (first[0].db_query, first[0].rank) == (first[1].db_query, first[1].rank)


def test_a_pool_of_one_is_the_best_query_as_before(make_env) -> None:  # noqa: ANN001
    env = make_env(first_query_pool=1)
    p = Participant(env.client(), "pool-one")
    p.to_learning()
    sel = _rows(env, QuerySelection, p.id)[0]
    config, scores = _prior_scores(env, p.id)
    scores[[config.practice_query, config.example_query]] = -np.inf
    assert sel.db_query == int(np.argmax(scores)) and sel.rank == 0


def test_pick_from_pool_ranks_and_bounds() -> None:
    scores = np.array([0.1, 0.9, 0.5, 0.7, 0.3])
    rng = np.random.default_rng(1)
    picks = [pick_from_pool(scores, "information", [1], rng, pool=2) for _ in range(200)]
    assert {p.index for p in picks} == {3, 2}  # 0.9 is excluded: the two best left
    assert all(p.rank == (0 if p.index == 3 else 1) for p in picks)
    vol = pick_from_pool(scores, "volume", [], np.random.default_rng(0), pool=1)
    assert (vol.index, vol.rank) == (0, 0)  # volume removal: the smallest score is best
    whole = {pick_from_pool(scores, "information", [], rng, pool=50).index for _ in range(300)}
    assert whole == set(range(5))  # a pool larger than the database: any allowed query
