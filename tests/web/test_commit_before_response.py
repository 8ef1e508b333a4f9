"""Every acknowledged write is committed before its response starts (issue 11, item 2).

In-process: an ASGI trace of each write route (joins, the admin API, a dashboard form) shows
the database COMMIT before the first ``http.response.start`` message; a failing commit is the
response (503) and stores nothing. Real server: SIGKILL at ``request:before_commit`` (the
session's commit, after the handler) never leaves a 2xx behind, and a SIGKILL right after each
2xx loses no acknowledged write.
"""

from __future__ import annotations

import sqlite3
import warnings
from pathlib import Path

import httpx
import pytest
from sqlalchemy import event
from sqlalchemy import exc as sa_exc

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
    from fastapi.testclient import TestClient

from app.study.models import Participant as ParticipantRow
from tests.web.helpers import ADMIN, SLUG, Participant
from tests.web.test_security import admin_login


class Trace:
    """An ASGI wrapper recording response messages, and the engine's commits, in order."""

    def __init__(self, app, engine) -> None:  # noqa: ANN001
        self.app, self.events = app, []
        event.listen(engine, "commit", lambda _conn: self.events.append("commit"))

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001
        async def traced(message: dict) -> None:
            if message["type"] == "http.response.start":
                self.events.append("response")
            await send(message)

        await self.app(scope, receive, traced)

    def check(self, response: httpx.Response, status: int) -> None:
        """The response has ``status`` and a commit came before it and none after it."""
        assert response.status_code == status, response.text
        first = self.events.index("response")
        assert "commit" in self.events[:first], self.events
        assert "commit" not in self.events[first:], self.events
        self.events.clear()


@pytest.fixture
def traced(env):  # noqa: ANN001, ANN201
    trace = Trace(env.app, env.app.state.engine)
    with TestClient(trace) as client:
        trace.events.clear()
        yield trace, client


def test_joins_and_admin_writes_commit_before_the_response_starts(traced, query_db_path) -> None:  # noqa: ANN001
    trace, client = traced
    join = client.post(f"/api/v1/studies/{SLUG}/participants", json={"external_id": "p1"})
    trace.check(join, 201)
    config = {"query_db": str(query_db_path), "n_queries": 2, "samples": 200}
    body = {"slug": "second", "name": "Second", "config": config}
    trace.check(client.post("/api/v1/admin/studies", json=body, headers=ADMIN), 201)
    patch = client.patch("/api/v1/admin/studies/second", json={"name": "2nd"}, headers=ADMIN)
    trace.check(patch, 200)
    for action in ("open", "pause", "close"):
        trace.check(client.post(f"/api/v1/admin/studies/second/{action}", headers=ADMIN), 200)
    pid = join.json()["participant_id"]
    trace.check(client.delete(f"/api/v1/admin/participants/{pid}", headers=ADMIN), 200)


def test_dashboard_forms_commit_before_the_response_starts(traced) -> None:  # noqa: ANN001
    trace, client = traced
    assert admin_login(client).status_code == 303
    page = client.get(f"/admin/studies/{SLUG}")
    csrf = page.text.split('name="csrf_token" value="', 1)[1].split('"', 1)[0]
    trace.events.clear()
    form = {"action": "pause", "csrf_token": csrf}
    status = client.post(f"/admin/studies/{SLUG}/status", data=form, follow_redirects=False)
    trace.check(status, 303)


def test_a_failing_commit_is_the_response(env, monkeypatch) -> None:  # noqa: ANN001
    client = env.client()

    def fail(_session) -> None:  # noqa: ANN001
        raise sa_exc.OperationalError("COMMIT", {}, Exception("disk I/O error"))

    monkeypatch.setattr(env.app.state.sessions.class_, "commit", fail)
    response = client.post(f"/api/v1/studies/{SLUG}/participants", json={"external_id": "p1"})
    assert response.status_code == 503, response.text
    assert response.headers["retry-after"] == "2"
    monkeypatch.undo()
    assert env.count(ParticipantRow) == 0
    assert Participant(client, "p1").join.status_code == 201  # nothing half-stored


# --- a real server, killed ----------------------------------------------------------------


def _rows(db_path: Path, sql: str) -> list[tuple]:
    conn = sqlite3.connect(db_path, timeout=30)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def test_a_kill_before_the_commit_leaves_no_acknowledged_join(serve, study_db) -> None:  # noqa: ANN001
    db = study_db("kill.sqlite3", n_ratings=0)
    server = serve(db, fault="request:before_commit")
    # no 2xx: the server died before answering
    with httpx.Client(base_url=server.url, timeout=60) as http, pytest.raises(httpx.TransportError):
        http.post(f"/api/v1/studies/{SLUG}/participants", json={"external_id": "p1"})
    assert server.process.wait(timeout=30) == -9
    assert _rows(db, "SELECT external_id FROM participants") == []


def test_a_kill_right_after_each_2xx_loses_no_acknowledged_write(
    serve,
    study_db,
    query_db_path,  # noqa: ANN001
) -> None:
    db = study_db("acked.sqlite3", n_ratings=0)
    config = {"query_db": str(query_db_path), "n_queries": 2, "samples": 200}
    steps = [
        ("POST", f"/api/v1/studies/{SLUG}/participants", {"external_id": "p1"}, None),
        ("POST", "/api/v1/admin/studies", {"slug": "b", "name": "B", "config": config}, ADMIN),
        ("PATCH", "/api/v1/admin/studies/b", {"name": "B2"}, ADMIN),
        ("POST", "/api/v1/admin/studies/b/open", None, ADMIN),
        ("POST", "/api/v1/admin/studies/b/pause", None, ADMIN),
        ("POST", "/api/v1/admin/studies/b/close", None, ADMIN),
        ("DELETE", "/api/v1/admin/participants/{pid}", None, ADMIN),
    ]
    pid = None
    for method, path, body, headers in steps:
        server = serve(db)
        with httpx.Client(base_url=server.url, timeout=60) as http:
            url = path.format(pid=pid)
            response = http.request(method, url, json=body, headers=headers)
            server.process.kill()  # SIGKILL the moment the 2xx is read
        assert response.status_code in (200, 201), response.text
        server.process.wait(timeout=30)
        pid = pid or response.json()["participant_id"]
    assert _rows(db, "SELECT slug, name, status FROM studies WHERE slug = 'b'") == [
        ("b", "B2", "closed")
    ]
    assert _rows(db, "SELECT id FROM participants") == []
    assert _rows(db, "SELECT count(*) FROM participant_tokens") == [(0,)]
