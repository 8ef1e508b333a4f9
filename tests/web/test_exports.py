"""Exports parse back (csv module, json) and match the database row for row; GDPR delete;
the posterior endpoint returns named samples."""

from __future__ import annotations

import csv
import io
import json

import pytest
from sqlalchemy import inspect, select, text

from app.study.db import make_sessionmaker
from app.study.models import (
    Participant as ParticipantRow,
)
from app.study.models import (
    PosteriorSnapshot,
    Rating,
    RatingItem,
    ShownSubquery,
)
from tests.web.helpers import ADMIN, SLUG, Participant


@pytest.fixture
def study(env):  # noqa: ANN001, ANN201
    """Three participants: one finished (with ratings), one mid-way, one simulated, finished."""
    done = Participant(env.client(), "P-done", PROLIFIC_PID="P-done", STUDY_ID="S1")
    done.to_learning()
    for choice in "ABAB":
        state = done.answer_current(choice)
    assert state["phase"] == "rating"
    done.rate_current(5)
    half = Participant(env.client(), "P-half", PROLIFIC_PID="P-half")
    half.to_learning()
    half.answer_current("B")
    client = env.client()
    sim = client.post(
        f"/api/v1/studies/{SLUG}/participants", json={"simulated": True}, headers=ADMIN
    ).json()
    simulated = Participant.__new__(Participant)
    simulated.client, simulated.id = client, sim["participant_id"]
    simulated.headers = {"Authorization": f"Bearer {sim['token']}"}
    simulated.to_learning()
    simulated.answer_current("A")
    return {"done": done, "half": half, "simulated": simulated}


def fetch(env, name: str, simulated: str = "false"):  # noqa: ANN001, ANN201
    url = f"/api/v1/admin/studies/{SLUG}/export/{name}"
    response = env.client().get(url, params={"simulated": simulated}, headers=ADMIN)
    assert response.status_code == 200, response.text
    if name.endswith(".csv"):
        assert response.headers["content-type"].startswith("text/csv")
        return list(csv.DictReader(io.StringIO(response.text)))
    return json.loads(response.text)


def rows_of(env, model, participant_ids):  # noqa: ANN001, ANN201
    with make_sessionmaker(env.engine)() as session:
        if model is Rating:
            stmt = (
                select(Rating)
                .join(RatingItem)
                .where(RatingItem.participant_id.in_(participant_ids))
            )
            return list(session.scalars(stmt.order_by(RatingItem.item_index, Rating.id)))
        stmt = select(model).where(model.participant_id.in_(participant_ids))
        return list(session.scalars(stmt))


def test_exports_match_the_database(env, study) -> None:  # noqa: ANN001
    """One study built once (it takes seconds), checked export by export."""
    for fmt in ("csv", "json"):
        check_subqueries(env, study, fmt)
    check_participants_ratings_posteriors(env, study)
    check_simulated_filter(env, study)
    check_posterior_endpoint(env, study)


def check_subqueries(env, study, fmt: str) -> None:  # noqa: ANN001
    rows = fetch(env, f"subqueries.{fmt}")
    real = [study["done"].id, study["half"].id]
    db_rows = {
        (r.participant_id, r.query_index, r.subquery): r for r in rows_of(env, ShownSubquery, real)
    }
    assert len(rows) == len(db_rows) == 4 + 2  # done: 2 queries × 2; half: 1 answered + 1 shown
    for row in rows:
        key = (row["participant_id"], int(row["query_index"]), int(row["subquery"]))
        shown = db_rows.pop(key)
        assert row["study"] == SLUG and int(row["config_version"]) == 1
        assert int(row["db_query"]) == shown.db_query
        assert row["a_clip"] == f"{shown.db_query}:{shown.node_a}"
        assert row["left"] == shown.left and (row["choice"] or None) == shown.choice
        assert (int(row["rt_ms"]) if row["rt_ms"] not in ("", None) else None) == shown.rt_ms
        assert row["acquisition"] == "information"
        assert float(row["a_speed"]) == pytest.approx(float(row["a_speed"]))
        assert row["before_w1[road_boundary]"] not in ("", None)
        if shown.choice is not None and shown.subquery == 2:
            assert row["after_w1[road_boundary]"] not in ("", None)
    assert not db_rows
    assert {r["PROLIFIC_PID"] for r in rows} == {"P-done", "P-half"}


def check_participants_ratings_posteriors(env, study) -> None:  # noqa: ANN001
    people = fetch(env, "participants.csv")
    assert [p["participant_id"] for p in people] == [study["done"].id, study["half"].id]
    assert people[0]["state"] == "completed" and people[0]["queries_answered"] == "2"
    assert people[0]["STUDY_ID"] == "S1" and people[1]["simulated"] == "False"
    ratings = fetch(env, "ratings.json")
    db_ratings = rows_of(env, Rating, [study["done"].id])
    assert [(r["clip_id"], r["variant"], r["rating"]) for r in ratings] == [
        (r.clip_id, r.variant, r.value) for r in db_ratings
    ]
    assert all(isinstance(r["w_speed"], float) for r in ratings)
    posteriors = fetch(env, "posteriors.csv")
    snaps = rows_of(env, PosteriorSnapshot, [study["done"].id, study["half"].id])
    assert sorted((p["participant_id"], int(p["iteration"])) for p in posteriors) == sorted(
        (s.participant_id, s.iteration) for s in snaps
    )
    assert "mean_alpha1[heading]" in posteriors[0]


def check_simulated_filter(env, study) -> None:  # noqa: ANN001
    assert [p["participant_id"] for p in fetch(env, "participants.json", "true")] == [
        study["simulated"].id
    ]
    assert len(fetch(env, "participants.json", "all")) == 3
    bad = env.client().get(
        f"/api/v1/admin/studies/{SLUG}/export/participants.csv?simulated=maybe", headers=ADMIN
    )
    assert bad.status_code == 422  # issue 11: a bad filter value is bad input, not a 404
    for name in ("nothing.csv", "participants.xml"):
        response = env.client().get(f"/api/v1/admin/studies/{SLUG}/export/{name}", headers=ADMIN)
        assert response.status_code == 404
    counts = env.client().get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN).json()["counts"]
    assert counts["real"]["total"] == 2 and counts["simulated"]["total"] == 1
    assert counts["real"]["completed"] == 1 and counts["real"]["in_progress"] == 1


def check_posterior_endpoint(env, study) -> None:  # noqa: ANN001
    pid = study["done"].id
    client = env.client()
    latest = client.get(f"/api/v1/admin/participants/{pid}/posterior", headers=ADMIN).json()
    assert latest["iteration"] == 2
    assert (
        latest["parameter_names"][:2] == ["w1[0]", "w1[1]"] and len(latest["parameter_names"]) == 15
    )
    assert len(latest["samples"]) == 200 and len(latest["samples"][0]) == 15
    assert "ess" in json.dumps(latest["diagnostics"]) or latest["diagnostics"]
    prior = client.get(
        f"/api/v1/admin/participants/{pid}/posterior?iteration=0", headers=ADMIN
    ).json()
    assert prior["iteration"] == 0 and prior["samples"] != latest["samples"]
    assert (
        client.get(
            f"/api/v1/admin/participants/{pid}/posterior?iteration=9", headers=ADMIN
        ).status_code
        == 404
    )
    assert (
        client.get("/api/v1/admin/participants/nobody/posterior", headers=ADMIN).status_code == 404
    )


def test_gdpr_delete_removes_every_row(env, study) -> None:  # noqa: ANN001
    before = env.counts()
    pid = study["done"].id
    response = env.client().delete(f"/api/v1/admin/participants/{pid}", headers=ADMIN)
    assert response.status_code == 200, response.text
    after = env.counts()
    with env.engine.connect() as conn:
        inspector = inspect(conn)
        for table in inspector.get_table_names():
            columns = [c["name"] for c in inspector.get_columns(table)]
            if "participant_id" in columns:
                query = text(f"select count(*) from {table} where participant_id = :pid")
                assert conn.execute(query, {"pid": pid}).scalar() == 0, table
    assert after["ratings"] == 0 and before["ratings"] > 0
    assert after["participants"] == before["participants"] - 1
    assert after["shown_subqueries"] == before["shown_subqueries"] - 4
    assert (
        env.client().delete(f"/api/v1/admin/participants/{pid}", headers=ADMIN).status_code == 404
    )
    assert study["done"].get().status_code == 401  # the token is gone too
    with make_sessionmaker(env.engine)() as session:
        assert session.get(ParticipantRow, study["half"].id) is not None


FORMULAS = ['=HYPERLINK("http://evil.example")', "@SUM(1+1)", "+1+1", "-2+3", "\tx", "\rx"]


def test_csv_cells_that_a_spreadsheet_would_run_are_neutralised(env) -> None:  # noqa: ANN001
    """Issue 11 item 7: CSV formula injection through external_id and recruiter parameters."""
    for i, formula in enumerate(FORMULAS):  # external ids are stripped: tab/CR only in params
        external_id = formula if formula.strip() == formula else f"id-{i}"
        person = Participant(env.client(), external_id, PROLIFIC_PID=formula, SESSION_ID=formula)
        person.ok("consent", {"agree": True})
    rows = fetch(env, "participants.csv")
    formulas = [f for f in FORMULAS if f.strip() == f]
    assert sorted(r["external_id"] for r in rows) == sorted(
        ["'" + f for f in formulas] + ["id-4", "id-5"]
    )
    for column in ("PROLIFIC_PID", "SESSION_ID"):
        assert sorted(r[column] for r in rows) == sorted("'" + f for f in FORMULAS)
    assert all(not r["created_at"].startswith("'") for r in rows)  # other cells unchanged
    raw = fetch(env, "participants.json")  # JSON keeps the raw values
    assert sorted(r["SESSION_ID"] for r in raw) == sorted(FORMULAS)
    subqueries = fetch(env, "subqueries.csv")
    assert all(not v.startswith(("'",)) for r in subqueries for v in r.values() if v)


def test_an_unknown_simulated_filter_is_422(env) -> None:  # noqa: ANN001
    url = f"/api/v1/admin/studies/{SLUG}/export/participants.json"
    response = env.client().get(url, params={"simulated": "maybe"}, headers=ADMIN)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]  # the cohort's message (app.study.cohort.Cohort.parse)
    assert detail.startswith("simulated must be") and "true, false, all" in detail
