"""The participant page's heartbeat (issue 27, item 3) through the API on a real database:
``POST /participant/heartbeat`` stamps the participant's last-seen time and nothing else, is
refused (401, nothing changed) without a valid token, and keeps a participant watching a clip
"alive" in monitoring; a screened-out participant is not counted in the funnel at the query
stored before their failed check; a slow rating item is flagged on the monitoring panel."""

from __future__ import annotations

from datetime import datetime, timedelta

import pytest
from sqlalchemy import select, update

from app.study.db import make_sessionmaker
from app.study.models import CheckAnswer, RatingItem, ShownSubquery, utcnow
from app.study.models import Participant as ParticipantRow
from app.web.settings import Settings
from tests.web.helpers import ADMIN, SLUG, Participant
from tests.web.test_attention_checks import answer_query, check_body, expected_of
from tests.web.test_cohorts import logged_in

HEARTBEAT = "/api/v1/participant/heartbeat"
MONITORING = f"/api/v1/admin/studies/{SLUG}/monitoring"


def last_seen(env, pid: str) -> datetime:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        return session.get_one(ParticipantRow, pid).last_seen_at.replace(tzinfo=None)


def snapshot(env, pid: str) -> dict:  # noqa: ANN001
    """Every column of the participant's row (to show a refused beat changed nothing)."""
    with make_sessionmaker(env.engine)() as session:
        row = session.get_one(ParticipantRow, pid)
        return {c.name: getattr(row, c.name) for c in ParticipantRow.__table__.columns}


def set_last_seen(env, pid: str, minutes_ago: float) -> datetime:  # noqa: ANN001
    then = utcnow() - timedelta(minutes=minutes_ago)
    with make_sessionmaker(env.engine)() as session:
        session.execute(
            update(ParticipantRow).where(ParticipantRow.id == pid).values(last_seen_at=then)
        )
        session.commit()
    return then.replace(tzinfo=None)


def test_a_heartbeat_stamps_last_seen_and_nothing_else(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "P-beat")
    p.to_learning()
    then = set_last_seen(env, p.id, 5)
    before = snapshot(env, p.id)
    response = p.client.post(HEARTBEAT, headers=p.headers)
    assert response.status_code == 204 and response.content == b""
    seen = last_seen(env, p.id)
    assert seen > then + timedelta(minutes=4)
    after = snapshot(env, p.id)
    changed = {k for k in before if before[k] != after[k]}
    assert changed <= {"last_seen_at", "updated_at"}  # no phase, step or flag work
    # the participant cookie (a page without sessionStorage) is enough too
    set_last_seen(env, p.id, 5)
    assert p.client.cookies.get(f"rdyn_p_{SLUG}")
    assert p.client.post(HEARTBEAT).status_code == 204  # no Authorization header
    assert last_seen(env, p.id) > then + timedelta(minutes=4)


def test_a_heartbeat_without_a_valid_token_is_refused_and_changes_nothing(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "P-target")
    p.to_learning()
    other = Participant(env.client(), "P-other")
    set_last_seen(env, p.id, 5)
    set_last_seen(env, other.id, 5)
    before = {pid: snapshot(env, pid) for pid in (p.id, other.id)}
    anonymous = env.client()  # no cookie
    for headers in ({}, {"Authorization": "Bearer not-a-token"}, {"Authorization": "Bearer "}):
        response = anonymous.post(HEARTBEAT, headers=headers)
        assert response.status_code == 401, (headers, response.text)
        assert "token" in response.json()["detail"]
    # the token of a participant who no longer exists (deleted by the admin)
    gone = Participant(env.client(), "P-gone")
    deleted = env.client().delete(f"/api/v1/admin/participants/{gone.id}", headers=ADMIN)
    assert deleted.status_code in (200, 204), deleted.text
    response = anonymous.post(HEARTBEAT, headers=gone.headers)
    assert response.status_code == 401, response.text
    assert {pid: snapshot(env, pid) for pid in (p.id, other.id)} == before


def test_a_participant_whose_page_beats_is_alive_and_one_who_left_is_idle(env) -> None:  # noqa: ANN001
    watching = Participant(env.client(), "P-watching")
    watching.to_learning()
    left = Participant(env.client(), "P-left")
    left.to_learning()
    for pid in (watching.id, left.id):
        set_last_seen(env, pid, 3)  # both got their clip 3 minutes ago and sent no answer
    assert watching.client.post(HEARTBEAT, headers=watching.headers).status_code == 204
    data = env.client().get(MONITORING, headers=ADMIN).json()
    active = {row["external_id"]: row for row in data["active"]}
    assert active["P-watching"]["alive"] and not active["P-watching"]["idle"]
    assert active["P-left"]["idle"] and not active["P-left"]["alive"]
    assert data["n_idle"] == 1 and data["idle_after_seconds"] == 90


def test_the_funnel_stops_a_screened_out_participant_at_the_failed_check(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, n_queries=2)
    p = Participant(env.client(), "P-screened")
    p.to_learning()
    step = answer_query(p)["step"]
    assert step["kind"] == "check"
    with make_sessionmaker(env.engine)() as session:  # query 2 is stored before the check
        stored = session.scalars(
            select(ShownSubquery.query_index).where(ShownSubquery.participant_id == p.id)
        ).all()
        (check,) = session.scalars(select(CheckAnswer).where(CheckAnswer.participant_id == p.id))
    assert 1 in stored and check.after_query == 1
    on_check = env.client().get(MONITORING, headers=ADMIN).json()
    assert on_check["active"][0]["step"] == "attention check 1"
    wrong = "B" if expected_of(env, p.id) == "A" else "A"
    assert p.ok("checks", check_body(step, wrong))["phase"] == "screened_out"
    data = env.client().get(MONITORING, headers=ADMIN).json()
    funnel = {s["step"]: s["reached"] for s in data["funnel"]["steps"]}
    assert funnel["query 1"] == 1 and funnel["query 2"] == 0 and funnel["rating 1"] == 0
    assert data["funnel"]["outcomes"]["screened_out"] == 1
    funnel_on_check = {s["step"]: s["reached"] for s in on_check["funnel"]["steps"]}
    assert funnel_on_check["query 2"] == 0


def test_a_slow_rating_item_is_flagged_on_the_monitoring_panel(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "P-rating")
    p.to_learning()
    for _ in range(4):
        p.answer_current("A")
    step = p.state()["step"]
    assert step["kind"] == "rating"
    with make_sessionmaker(env.engine)() as session:  # as the 34.3 s item of issue 27
        session.execute(
            update(RatingItem).where(RatingItem.participant_id == p.id).values(seconds=34.3)
        )
        session.commit()
    data = env.client().get(MONITORING, headers=ADMIN).json()
    assert data["n_slow_items"] == 1
    assert data["slow_items"] == [
        {"participant_id": p.id, "external_id": "P-rating", "item_index": 0, "seconds": 34.3}
    ]
    (row,) = data["active"]
    assert row["slow_items"] == 1 and row["step"] == "rating 1"
    page = logged_in(env).get(f"/admin/studies/{SLUG}").text
    assert '<span data-stat="n_slow_items">1</span> slow rating items' in page
    assert 'data-slow-items="1">1 slow item</span>' in page
    assert '<tr data-item="0">' in page and "34.3 s" in page


def test_the_heartbeat_period_is_a_setting_rendered_into_the_page(make_env) -> None:  # noqa: ANN001
    assert Settings.from_env({}).page_heartbeat_seconds == 20.0
    for bad in ("0", "-1", "31", "nan"):
        with pytest.raises(ValueError, match="page_heartbeat_seconds"):
            Settings.from_env({"RDYN_PAGE_HEARTBEAT_SECONDS": bad})
    env = make_env(server={"page_heartbeat_seconds": 5.0})
    page = env.client().get(f"/s/{SLUG}").text
    assert '<script src="/static/js/heartbeat.js" data-seconds="5.0" defer></script>' in page
