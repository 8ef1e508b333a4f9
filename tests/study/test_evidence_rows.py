"""The model evidence the learning steps store (``app.study.learning.evidence``), without a
database: the study model's figure is the live sampler's exactly when its snapshot holds it
and the study's prior is the alternatives' (bounded uniform), and a replay otherwise."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest

from app.core.evidence import model_evidence
from app.driving.querydb import QueryDatabase
from app.study.config import StudyConfig
from app.study.learning import evidence, snapshots
from app.study.learning import posterior as post

M = 40
ANSWERS = [post.AnsweredQuery(q, list(c)) for q, c in ((5, "AB"), (17, "BB"), (42, "AA"))]


@pytest.fixture(scope="module")
def world(query_db_path):  # noqa: ANN001, ANN201
    config = StudyConfig(query_db=str(query_db_path), samples=M, n_queries=len(ANSWERS))
    return config, QueryDatabase.load(query_db_path)


def final_snapshot(config: StudyConfig, db: QueryDatabase, seed: int) -> tuple:
    spec = config.model_spec()
    prior = post.study_prior(spec, None, config.prior_bound)
    smc, posterior = post.recompute(
        spec, db, seed, M, ANSWERS, prior, mode_jumps=config.mode_jumps == "yes"
    )
    return smc, snapshots.encode(smc, posterior, len(ANSWERS))


def replayed(config: StudyConfig, db: QueryDatabase, seed: int, live: float | None):  # noqa: ANN201
    spec = config.model_spec()
    return model_evidence(
        spec,
        post.answer_data(spec, db, ANSWERS),
        prior_bound=config.prior_bound,
        samples=M,
        seed=seed,
        mode_jumps=config.mode_jumps == "yes",
        log_evidence=live,
    )


def test_the_study_model_figure_is_the_live_samplers(world) -> None:  # noqa: ANN001
    config, db = world
    smc, row = final_snapshot(config, db, seed=11)
    assert evidence.sampler_log_evidence(config, row) == smc.log_evidence
    computed = evidence.compute_evidence(config, 11, ANSWERS, row, db)
    expected = replayed(config, db, 11, smc.log_evidence)
    assert computed.source == evidence.SAMPLER and computed.iteration == len(ANSWERS)
    assert computed.log_evidence == expected.log_evidence == smc.log_evidence
    assert computed.log_evidence_one_mode == expected.log_evidence_one_mode
    assert computed.log_evidence_no_switch == expected.log_evidence_no_switch
    assert computed.samples == M and computed.seconds >= 0


def test_a_jump_start_prior_or_an_old_snapshot_is_replayed(world) -> None:  # noqa: ANN001
    """The jump-start Gaussian prior is not the alternatives' prior, and a snapshot stored
    before the evidence was kept has no log_z: the study model is replayed from the uniform
    prior, as ``model_evidence`` without a figure does."""
    config, db = world
    _, row = final_snapshot(config, db, seed=12)
    p = config.model_spec().n_params
    gaussian = replace(config, prior={"mean": [0.0] * p, "cov": np.eye(p).tolist()})
    assert evidence.sampler_log_evidence(gaussian, row) is None
    state = snapshots.decode_state(row)
    buf = io.BytesIO()
    np.savez(buf, **{k: state[k] for k in ("particles", "log_w", "loglik")})
    old = snapshots.SnapshotRow(**{**row.columns(), "state_arrays": buf.getvalue()})
    assert evidence.sampler_log_evidence(config, old) is None
    assert evidence.sampler_log_evidence(config, None) is None
    expected = replayed(config, db, 12, None)
    for cfg, snap in ((gaussian, row), (config, old)):
        computed = evidence.compute_evidence(cfg, 12, ANSWERS, snap, db)
        assert computed.source == evidence.REPLAY
        assert computed.log_evidence == expected.log_evidence
        assert computed.log_evidence_no_switch == expected.log_evidence_no_switch
