"""The snapshot codec keeps the SMC's log evidence (issue 29) and reads snapshots stored
without it (the evidence then unknown, the continuation unchanged)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from app.driving.querydb import QueryDatabase
from app.study.config import StudyConfig
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.models import PosteriorSnapshot

M = 40
ANSWERS = [
    post.AnsweredQuery(q, list(c))
    for q, c in ((5, "AB"), (17, "BB"), (42, "AA"), (60, "BB"), (61, "BA"), (70, "BA"))
]


@pytest.fixture(scope="module")
def world(query_db_path):  # noqa: ANN001, ANN201
    config = StudyConfig(query_db=str(query_db_path), samples=M)
    return config.model_spec(), QueryDatabase.load(query_db_path)


def stored(row: snapshots.SnapshotRow) -> PosteriorSnapshot:
    row.state = json.loads(json.dumps(row.state))  # as the database column holds it
    return PosteriorSnapshot(participant_id="p", **row.columns())


def test_a_snapshot_keeps_the_log_evidence_and_continues_it(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 21, M, ANSWERS[:3])
    state = snapshots.decode_state(stored(snapshots.encode(smc, posterior, 3)))
    np.testing.assert_array_equal(state["log_z"], smc.population_log_evidence)
    continued, _ = post.advance(spec, db, state, ANSWERS)
    straight, _ = post.recompute(spec, db, 21, M, ANSWERS)
    assert continued.log_evidence == straight.log_evidence is not None


def test_a_snapshot_stored_before_the_evidence_decodes_with_it_unknown(world) -> None:  # noqa: ANN001
    spec, db = world
    smc, posterior = post.recompute(spec, db, 22, M, ANSWERS[:3])
    row = snapshots.encode(smc, posterior, 3)
    old = io.BytesIO()  # the state arrays as written before issue 29
    with np.load(io.BytesIO(row.state_arrays)) as arrays:
        np.savez(old, **{k: arrays[k] for k in ("particles", "log_w", "loglik")})
    row.state_arrays = old.getvalue()
    state = snapshots.decode_state(stored(row))
    assert state["log_z"] is None
    continued, after = post.advance(spec, db, state, ANSWERS)
    _, straight = post.recompute(spec, db, 22, M, ANSWERS)
    assert continued.log_evidence is None
    np.testing.assert_array_equal(after.samples, straight.samples)
