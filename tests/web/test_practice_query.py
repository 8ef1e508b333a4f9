"""The practice question is a choice a person sees at once (issue 27 item 11): a study saved
with the default practice query gets the first query whose two options drive visibly apart
across the road, not two speeds of one path."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy.orm import Session

from app.driving.quality import CLEAR_CHOICE_SHIFT, clear_choice_query
from app.driving.querydb import QueryDatabase
from app.driving.sampling import MANOEUVRES
from app.study.config import AUTO_PRACTICE, StudyConfig, config_of
from app.study.models import Study
from tests.web.helpers import ADMIN


def lateral_gap(a: dict, b: dict) -> float:
    """The largest distance across the road between two clips' ego cars (clip JSON)."""
    xa, xb = np.array(a["ego"])[:, 0], np.array(b["ego"])[:, 0]
    return float(np.max(np.abs(xa - xb)))


def test_the_clear_choice_is_the_first_query_whose_options_drive_apart(query_db_path):
    db = QueryDatabase.load(query_db_path)
    q = clear_choice_query(db, skip=[1])
    ego = db.tree_states(q).ego_states[0]
    assert np.max(np.abs(ego[1, :, 0] - ego[2, :, 0])) >= CLEAR_CHOICE_SHIFT
    assert "drift_shoulder" not in {MANOEUVRES[int(db.manoeuvre[q, n])] for n in (1, 2)}
    for earlier in range(q):  # none before it qualifies
        e = db.tree_states(earlier).ego_states[0]
        drift = MANOEUVRES.index("drift_shoulder") in (db.manoeuvre[earlier, 1:3]).tolist()
        assert earlier == 1 or drift or np.max(np.abs(e[1, :, 0] - e[2, :, 0])) < CLEAR_CHOICE_SHIFT
    assert clear_choice_query(db, skip=[1, q]) > q


def test_a_new_study_gets_a_practice_whose_options_visibly_differ(env, tmp_path):
    """A database whose query 0 (the practice until issue 27) is two speeds of one path: the
    saved study's practice is a later query whose options drive apart across the road."""
    from app.driving.querydb import build_query_database

    db = build_query_database(60, 2, 5)
    path = tmp_path / "q60.npz"
    db.save(path)
    zero = db.tree_states(0).ego_states[0]
    assert np.max(np.abs(zero[1, :, 0] - zero[2, :, 0])) < CLEAR_CHOICE_SHIFT  # the cause
    body = {"slug": "s2", "name": "Second", "config": {"query_db": str(path)}}
    client = env.client()
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 201, response.text
    with Session(env.engine) as session:
        config = config_of(session.query(Study).filter_by(slug="s2").one())
    assert config.practice_query == clear_choice_query(db, skip=[config.example_query]) > 0
    assert client.post("/api/v1/admin/studies/s2/open", headers=ADMIN).status_code == 200
    join = client.post("/api/v1/studies/s2/participants", json={"params": {}})
    headers = {"Authorization": f"Bearer {join.json()['token']}"}
    client.post("/api/v1/participant/consent", json={"agree": True}, headers=headers)
    step = client.post("/api/v1/participant/advance", json={}, headers=headers).json()["step"]
    assert step["kind"] == "practice"
    assert lateral_gap(step["options"]["A"], step["options"]["B"]) >= CLEAR_CHOICE_SHIFT


def test_an_explicit_practice_query_is_kept_and_a_bad_one_refused(env, query_db_path):
    client = env.client()
    body = {"slug": "s3", "name": "Third", "config": {"query_db": str(query_db_path),
                                                      "practice_query": 0}}  # fmt: skip
    assert client.post("/api/v1/admin/studies", json=body, headers=ADMIN).status_code == 201
    with Session(env.engine) as session:
        assert config_of(session.query(Study).filter_by(slug="s3").one()).practice_query == 0
    before = env.counts()
    body = {"slug": "s4", "name": "Fourth", "config": {"query_db": str(query_db_path),
                                                      "practice_query": -2}}  # fmt: skip
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 422 and "Practice query" in response.text
    assert env.counts() == before


@pytest.mark.parametrize("stored", [{"samples": 200}, {"samples": 200, "practice_query": 5}])
def test_a_configuration_stored_before_the_automatic_choice_keeps_its_query(stored):
    expected = stored.get("practice_query", 0)
    assert StudyConfig.from_json(stored).practice_query == expected
    assert StudyConfig().practice_query == AUTO_PRACTICE
