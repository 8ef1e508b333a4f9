"""Monitoring (issue 12, item 5) through the API on a real database: time in the current
step, a stuck participant flagged, the drop-off funnel, the heartbeat rows the app's lifespan
writes, a dead server shown as not alive, and server errors counted (a real 500)."""

from __future__ import annotations

import shutil
import sqlite3
import time
import warnings
from datetime import timedelta

import pytest
from sqlalchemy import select, update

from app.study.db import make_sessionmaker
from app.study.models import (
    Participant as ParticipantRow,
)
from app.study.models import (
    PracticeAnswer,
    ServerError,
    ShownSubquery,
    WorkerHeartbeat,
    utcnow,
)
from tests.web.helpers import ADMIN, SLUG, Participant
from tests.web.test_cohorts import logged_in
from tests.web.test_security import short_busy_app

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

MONITORING = f"/api/v1/admin/studies/{SLUG}/monitoring"


def wait_for(condition, timeout: float = 60.0, what: str = "condition"):  # noqa: ANN001, ANN201
    """Poll ``condition()`` until it returns something truthy (never a fixed sleep)."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def backdate(env, pid: str, minutes: float) -> None:  # noqa: ANN001
    """Move every sign of the participant's progress ``minutes`` into the past."""
    then = utcnow() - timedelta(minutes=minutes)
    with make_sessionmaker(env.engine)() as session:
        session.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == pid)
            .values(created_at=then, consented_at=then, last_seen_at=then, step_started_at=then)
        )
        for model, columns in (
            (ShownSubquery, ("shown_at",)),
            (PracticeAnswer, ("created_at",)),
        ):
            session.execute(
                update(model)
                .where(model.participant_id == pid)
                .values(**dict.fromkeys(columns, then))
            )
        session.execute(
            update(ShownSubquery)
            .where(ShownSubquery.participant_id == pid, ShownSubquery.answered_at.is_not(None))
            .values(answered_at=then)
        )
        session.commit()


def test_time_in_step_stuck_and_the_funnel(make_env) -> None:  # noqa: ANN001
    env = make_env(stuck_minutes=5)
    done = Participant(env.client(), "P-done")
    done.to_learning()
    for _ in range(4):
        state = done.answer_current("A")
    done.rate_current(4)
    stalled = Participant(env.client(), "P-stalled")
    stalled.to_learning()
    stalled.answer_current("B")  # query 1 sub-query 1 answered; 1.2 shown
    left = Participant(env.client(), "P-left")
    left.to_learning()
    declined = Participant(env.client(), "P-declined")
    declined.ok("consent", {"agree": False})
    Participant(env.client(), "P-joined")
    backdate(env, stalled.id, 20)
    backdate(env, left.id, 20)
    assert stalled.get().status_code == 200  # the page still polls: last seen now

    data = env.client().get(MONITORING, headers=ADMIN).json()
    assert state["phase"] == "rating"
    active = {row["external_id"]: row for row in data["active"]}
    assert set(active) == {"P-stalled", "P-left", "P-joined"}
    assert active["P-stalled"]["step"] == "query 1.2"
    assert active["P-stalled"]["stuck"] is True and active["P-stalled"]["alive"] is True
    assert active["P-stalled"]["seconds_in_step"] >= 19 * 60
    assert active["P-left"]["step"] == "query 1.1"
    assert active["P-left"]["stuck"] is False and active["P-left"]["idle"] is True
    assert active["P-joined"]["step"] == "consent" and active["P-joined"]["stuck"] is False
    assert active["P-joined"]["seconds_in_step"] < 120
    assert data["n_stuck"] == 1 and data["stuck_minutes"] == 5

    funnel = {s["step"]: s["reached"] for s in data["funnel"]["steps"]}
    assert list(funnel) == [
        "joined", "consented", "instructions", "practice",
        "query 1", "query 2", "rating 1", "done",
    ]  # fmt: skip
    assert funnel == {
        "joined": 5,
        "consented": 3,
        "instructions": 3,
        "practice": 3,
        "query 1": 3,
        "query 2": 1,
        "rating 1": 1,
        "done": 1,
    }
    assert data["funnel"]["outcomes"] == {"declined": 1, "screened_out": 0, "timed_out": 0}
    assert data["funnel"]["total"] == 5

    admin = logged_in(env)
    board = admin.get(f"/admin/studies/{SLUG}.json").json()
    assert board["monitoring"]["funnel"] == data["funnel"]  # the page's JSON twin has it too
    page = admin.get(f"/admin/studies/{SLUG}").text
    assert 'data-stuck="true"' in page and 'data-step="query 2"' in page


def test_a_bad_stuck_minutes_is_refused(env) -> None:  # noqa: ANN001
    for bad in (0, 1441, "ten"):
        response = env.client().patch(
            f"/api/v1/admin/studies/{SLUG}", json={"config": {"stuck_minutes": bad}}, headers=ADMIN
        )
        assert response.status_code == 422, response.text
        assert "stuck_minutes" in response.json()["detail"]


def test_heartbeats_from_the_lifespan_and_a_dead_server(env) -> None:  # noqa: ANN001
    client = env.client()  # entering the client runs the app's lifespan: heartbeats start

    def workers() -> list[dict]:
        return client.get(MONITORING, headers=ADMIN).json()["workers"]

    mine = wait_for(lambda: [w for w in workers() if w["alive"]], what="heartbeats")
    assert {w["role"] for w in mine} == {"server", "selection", "planner"}
    assert len({w["server"] for w in mine}) == 1
    person = Participant(client, "P-sel")
    person.to_learning()  # one selection was made in this process
    selection = wait_for(
        lambda: [w for w in workers() if w["role"] == "selection" and w["last_item_at"]],
        what="the selection's time in a heartbeat",
    )
    assert selection[0]["queue_length"] >= 0 and selection[0]["last_item_at"].endswith("+00:00")
    with make_sessionmaker(env.engine)() as session:
        session.add(
            WorkerHeartbeat(
                server="gone:1",
                role="planner",
                alive_at=utcnow() - timedelta(seconds=60),
                queue_length=3,
            )
        )
        session.commit()
    dead = [w for w in workers() if w["server"] == "gone:1"]
    assert dead and dead[0]["alive"] is False and dead[0]["queue_length"] == 3
    page = logged_in(env).get(f"/admin/studies/{SLUG}").text
    assert 'data-alive="false"' in page and "gone:1" in page


def test_a_server_error_is_counted(make_env, tmp_path, query_db_path) -> None:  # noqa: ANN001
    broken = tmp_path / "broken.npz"
    shutil.copy(query_db_path, broken)
    env = make_env(query_db=str(broken))
    broken.write_bytes(b"not a query database")  # every later load fails: a real 500
    client = TestClient(env.app, raise_server_exceptions=False)
    with client:
        response = client.get(f"/api/v1/admin/studies/{SLUG}/export/ratings.csv", headers=ADMIN)
        assert response.status_code == 500
        assert response.json() == {"detail": "Internal server error"}

        def rows() -> list:
            with make_sessionmaker(env.engine)() as session:
                return list(session.scalars(select(ServerError)))

        [row] = wait_for(rows, what="the ServerError row")
        assert row.study_slug == SLUG and row.status == 500
        assert row.path == f"/api/v1/admin/studies/{SLUG}/export/ratings.csv"
        errors = client.get(MONITORING, headers=ADMIN).json()["errors"]
        assert errors["study_total"] == errors["total"] == 1
        assert errors["study_last_24h"] == errors["last_24h"] == 1
        assert errors["latest"][0]["status"] == 500


def test_a_busy_database_is_counted_in_the_heartbeat_not_written(env) -> None:  # noqa: ANN001
    if not env.url.startswith("sqlite"):
        pytest.skip("holds a SQLite file lock")
    before = env.count(ServerError)
    with TestClient(short_busy_app(env)) as client:
        start = _busy_count(client)
        holder = sqlite3.connect(env.url.split(":///", 1)[1], isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
        try:
            join = client.post(f"/api/v1/studies/{SLUG}/participants", json={"params": {}})
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert join.status_code == 503
        wait_for(lambda: _busy_count(client) > start, timeout=30, what="busy_503 in a beat")
    assert env.count(ServerError) == before  # nothing written for the busy database


def _busy_count(client) -> int:  # noqa: ANN001
    workers = client.get(MONITORING, headers=ADMIN).json()["workers"]
    return max(
        (w["detail"].get("busy_503", 0) for w in workers if w["role"] == "server"), default=0
    )
