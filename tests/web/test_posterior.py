"""Selections and posterior snapshots per query; recomputation, crash rebuild and replay."""

from __future__ import annotations

import threading

import numpy as np
from sqlalchemy import delete, select, update

from app.study import seeds
from app.study.config import StudyConfig
from app.study.db import make_sessionmaker
from app.study.learning import answered_queries
from app.study.learning import posterior as post
from app.study.learning import snapshots as snapshot_rows
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant as ParticipantRow
from app.study.models import PosteriorSnapshot, QuerySelection
from tests.web.helpers import Participant, answering


def stored(env, model, participant_id: str, order):
    with make_sessionmaker(env.engine)() as session:
        stmt = select(model).where(model.participant_id == participant_id).order_by(order)
        return list(session.scalars(stmt))


def recomputed(env, participant_id: str, config: StudyConfig) -> list[snapshot_rows.SnapshotRow]:
    """The snapshots rebuilt from the stored answers and the seed alone, per iteration."""
    with make_sessionmaker(env.engine)() as session:
        seed = session.get_one(ParticipantRow, participant_id).seed
        answered = answered_queries(session=session, participant_id=participant_id, s=2)
    db = LearningRuntime().query_db(config)
    out, spec = [], config.model_spec()
    prior = post.study_prior(spec, config.prior, config.prior_bound)
    for n in range(len(answered) + 1):
        smc, posterior = post.recompute(
            spec, db, seed, 200, answered[:n], prior, mode_jumps=config.mode_jumps == "yes"
        )
        out.append(snapshot_rows.encode(smc, posterior, n))
    return out


def config_of(env) -> StudyConfig:
    from app.study.models import Study

    with make_sessionmaker(env.engine)() as session:
        return StudyConfig.from_json(session.scalars(select(Study)).one().config)


def test_each_query_stores_its_selection_score_and_a_posterior_snapshot(make_env):
    env = make_env(n_queries=3, n_ratings=0)
    p = answering(env, None, "ABBABA")
    selections = stored(env, QuerySelection, p.id, QuerySelection.query_index)
    assert [s.query_index for s in selections] == [0, 1, 2]
    assert all(s.acquisition == "information" and s.score > 0 for s in selections)
    assert len({s.db_query for s in selections}) == 3
    assert not {s.db_query for s in selections} & {0, 1}  # practice and example queries
    snapshots = stored(env, PosteriorSnapshot, p.id, PosteriorSnapshot.iteration)
    assert [s.iteration for s in snapshots] == [0, 1, 2, 3]
    for snap in snapshots:
        samples, weights = snapshot_rows.samples_of(snap)
        assert samples.shape == (200, 15) and samples.dtype == np.float32
        assert np.isclose(weights.sum(), 1.0)
        assert snap.diagnostics["sampler"] == "smc" and snap.seconds >= 0


def test_the_posterior_recomputed_from_the_answers_equals_the_stored_one(make_env):
    env = make_env(n_queries=3, n_ratings=0)
    p = answering(env, None, "BBAABA")
    snapshots = stored(env, PosteriorSnapshot, p.id, PosteriorSnapshot.iteration)
    for snap, again in zip(snapshots, recomputed(env, p.id, config_of(env)), strict=True):
        assert snap.samples == again.samples and snap.weights == again.weights
        assert snap.state_arrays == again.state_arrays and snap.state == again.state


def test_a_lost_snapshot_is_rebuilt_and_sessions_with_one_seed_replay(make_env):
    env = make_env(n_queries=3, n_ratings=0)
    a, b = Participant(env.client()), Participant(env.client())
    with make_sessionmaker(env.engine)() as session, session.begin():
        session.execute(update(ParticipantRow).values(seed=12345))
    a.to_learning()
    b.to_learning()
    for i, choice in enumerate("ABAABB"):
        if i == 3:  # a crash lost a's snapshot after query 1: it must be rebuilt
            with make_sessionmaker(env.engine)() as session, session.begin():
                session.execute(
                    delete(PosteriorSnapshot).where(
                        PosteriorSnapshot.participant_id == a.id, PosteriorSnapshot.iteration == 1
                    )
                )
        state_a, state_b = a.answer_current(choice), b.answer_current(choice)
        if state_a["phase"] == "learning":  # the same pending step, sides included
            assert state_a == state_b
    sel_a = [s.db_query for s in stored(env, QuerySelection, a.id, QuerySelection.query_index)]
    sel_b = [s.db_query for s in stored(env, QuerySelection, b.id, QuerySelection.query_index)]
    assert sel_a == sel_b
    snaps_a = stored(env, PosteriorSnapshot, a.id, PosteriorSnapshot.iteration)
    snaps_b = stored(env, PosteriorSnapshot, b.id, PosteriorSnapshot.iteration)
    assert [s.iteration for s in snaps_a] == [0, 2, 3]
    assert [s.samples for s in snaps_a] == [s.samples for s in snaps_b if s.iteration != 1]


def test_a_double_submit_of_the_last_subquery_updates_once(make_env):
    env = make_env(n_queries=2, n_ratings=0)
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    step = p.state()["step"]
    body = {"query_index": 0, "subquery": step["subquery"], "choice": "B", "rt_ms": 10}
    results = []

    def send() -> None:
        client = env.client()
        response = client.post("/api/v1/participant/answers", json=body, headers=p.headers)
        results.append((response.status_code, response.json()))

    threads = [threading.Thread(target=send) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [code for code, _ in results] == [200, 200, 200]
    assert all(state == results[0][1] for _, state in results)
    assert env.counts()["posterior_snapshots"] == 2 and env.counts()["query_selections"] == 2


def replayed_selection(env, participant_id: str, config: StudyConfig, iteration: int) -> int:
    """The query a selector built from the study's settings picks from the stored snapshot."""
    from app.core.acquisition import QuerySelector

    pass

    with make_sessionmaker(env.engine)() as session:
        seed = session.get_one(ParticipantRow, participant_id).seed
    snap = stored(env, PosteriorSnapshot, participant_id, PosteriorSnapshot.iteration)[iteration]
    chosen = stored(env, QuerySelection, participant_id, QuerySelection.query_index)
    db = LearningRuntime().query_db(config)
    selector = QuerySelector(
        db.features, config.model_spec(), "information", screen=config.screening()
    )
    samples, weights = snapshot_rows.samples_of(snap)
    exclude = sorted({*(c.db_query for c in chosen[:iteration]), 0, 1})
    rng = seeds.participant_rng(seed, seeds.PURPOSE_SELECT, iteration)
    return selector.select(samples.astype(float), weights, exclude=exclude, rng=rng).index


def test_selections_follow_the_studys_screening_setting(make_env):
    """Screening is on by default (128 draws, 256 candidates; M = 200 here) and 0 turns it
    off; either way the stored selection is the one its setting makes from the stored
    posterior (the participant's own selection RNG)."""
    for screen_particles in (128, 0):
        env = make_env(n_queries=3, n_ratings=0, screen_particles=screen_particles)
        config = config_of(env)
        assert config.screen_particles == screen_particles and config.screen_candidates == 256
        p = Participant(env.client())
        p.to_learning()
        for choice in "ABBA":
            p.answer_current(choice)
        chosen = stored(env, QuerySelection, p.id, QuerySelection.query_index)
        for iteration in (1, 2):
            assert chosen[iteration].db_query == replayed_selection(env, p.id, config, iteration)
        snap = stored(env, PosteriorSnapshot, p.id, PosteriorSnapshot.iteration)[1]
        samples, weights = snapshot_rows.samples_of(snap)
        choice = env.app.state.resources.select(  # the server's own selector, as it selects
            config, samples.astype(float), weights, exclude=[], rng=np.random.default_rng(0)
        )
        assert choice.screened == (256 if screen_particles else None)


def test_configs_stored_before_screening_keep_scoring_every_query():
    from dataclasses import asdict

    pass

    legacy = {k: v for k, v in asdict(StudyConfig()).items() if not k.startswith("screen_")}
    assert StudyConfig.from_json(legacy).screening() is None
    current = StudyConfig.from_json(asdict(StudyConfig()))
    assert (current.screen_particles, current.screen_candidates) == (128, 256)
    assert current.screening().particles == 128
