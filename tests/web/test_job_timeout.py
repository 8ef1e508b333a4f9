"""A learning or planner process that takes too long (hung) is stopped and replaced: the request
waiting for it gets 503 with Retry-After, nothing acknowledged is lost, and the resent request
computes the pending work in a new process (``RDYN_JOB_TIMEOUT``, ``ProcessSlots``)."""

from __future__ import annotations

from sqlalchemy import select

from app.study.db import make_sessionmaker
from app.study.models import QuerySelection, ShownSubquery
from tests.processes import gone
from tests.web.conftest import SLUG


def test_a_learning_job_over_the_timeout_is_a_503_and_the_resent_answer_goes_on(make_env) -> None:  # noqa: ANN001
    env = make_env(server={"learning_workers": 1, "job_timeout": 0.0})  # no limit at start-up
    client = env.client()
    slots = env.app.state.resources._learning
    token = client.post(f"/api/v1/studies/{SLUG}/participants", json={}).json()["token"]
    headers = {"Authorization": f"Bearer {token}"}
    post = lambda path, body: client.post(f"/api/v1/participant/{path}", json=body, headers=headers)  # noqa: E731
    post("consent", {"agree": True})
    post("advance", {})
    state = post("advance", {"choice": "A", "rt_ms": 900}).json()
    assert state["step"]["kind"] == "subquery"  # the first query, selected in the process
    (before,) = slots.pids()
    first = {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 800}
    assert post("answers", first).status_code == 200  # no numerical work: no process involved
    # The query-ending answer's update cannot finish within a microsecond: its process is
    # stopped, the answer (committed before the work started) stays stored.
    slots.timeout = 1e-6
    last = {"query_index": 0, "subquery": 2, "choice": "B", "rt_ms": 800}
    busy = post("answers", last)
    assert busy.status_code == 503 and busy.headers["Retry-After"]
    assert "retry" in busy.json()["detail"]
    assert slots.pids() == []  # retired; the next job starts a new process
    assert gone(before)
    with make_sessionmaker(env.engine)() as session:
        rows = session.scalars(select(ShownSubquery).order_by(ShownSubquery.subquery)).all()
        assert [(r.subquery, r.choice) for r in rows] == [(1, "A"), (2, "B")]
        assert len(session.scalars(select(QuerySelection)).all()) == 1  # the next not yet
    # The page resends: the same answer is not stored twice, the work runs in a new process.
    slots.timeout = None
    again = post("answers", last)
    assert again.status_code == 200, again.text
    step = again.json()["step"]
    assert (step["kind"], step["query_index"], step["subquery"]) == ("subquery", 1, 1)
    (after,) = slots.pids()
    assert after != before
    with make_sessionmaker(env.engine)() as session:
        assert len(session.scalars(select(ShownSubquery)).all()) == 3
        assert len(session.scalars(select(QuerySelection)).all()) == 2
