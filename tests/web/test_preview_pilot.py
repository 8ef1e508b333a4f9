"""Preview (admin only, nothing counted), the pilot link (stored, flagged, no lock) and clone,
through the real app and database."""

from __future__ import annotations

import re
from datetime import timedelta

from sqlalchemy import select, update

from app.study.db import make_sessionmaker
from app.study.models import Participant as ParticipantRow
from app.study.models import Study, StudyConfigVersion, utcnow
from tests.web.helpers import ADMIN, SLUG, logged_in

INTERNAL = "Internal codename Zebra-7"


def csrf_of(client, path: str) -> str:  # noqa: ANN001
    page = client.get(path)
    assert page.status_code == 200, page.text
    return re.search(r'name="csrf_token" value="([^"]+)"', page.text).group(1)


def draft(env, slug: str = "draft", **config: object) -> dict:  # noqa: ANN001
    """Create a draft study through the admin API; its StudyOut."""
    base = env.client().get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN).json()["config"]
    keep = ("query_db", "n_queries", "n_ratings", "samples", "planner_restarts")
    body = {"slug": slug, "name": INTERNAL, "config": {k: base[k] for k in keep} | config}
    created = env.client().post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert created.status_code == 201, created.text
    return created.json()


def stored(env) -> dict[str, int]:  # noqa: ANN001
    """Row counts of the study data (not the processes' heartbeats, written on their own)."""
    return {k: v for k, v in env.counts().items() if k != "worker_heartbeats"}


def rows(env, **where: object) -> list[ParticipantRow]:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        stmt = select(ParticipantRow).filter_by(**where).order_by(ParticipantRow.created_at)
        return list(session.scalars(stmt))


def join(client, slug: str, **body: object):  # noqa: ANN001, ANN201
    return client.post(f"/api/v1/studies/{slug}/participants", json=body)


def walk_to_learning(client, token: str) -> dict:  # noqa: ANN001
    headers = {"Authorization": f"Bearer {token}"}
    for path, body in (("consent", {"agree": True}), ("advance", {})):
        assert (
            client.post(f"/api/v1/participant/{path}", json=body, headers=headers).status_code
            == 200
        )
    state = client.post(
        "/api/v1/participant/advance", json={"choice": "A", "rt_ms": 900}, headers=headers
    )
    assert state.status_code == 200, state.text
    return state.json()


# --- preview ---------------------------------------------------------------------------------


def test_a_preview_needs_the_dashboard_session(env) -> None:  # noqa: ANN001
    before = stored(env)
    response = env.client().get(f"/admin/studies/{SLUG}/preview", follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"].startswith("/admin/login")
    with_token = env.client().get(
        f"/admin/studies/{SLUG}/preview", headers=ADMIN, follow_redirects=False
    )
    assert with_token.status_code == 303 and "login" in with_token.headers["location"]
    assert stored(env) == before


def test_a_preview_walks_a_draft_with_real_learning_and_counts_nowhere(env) -> None:  # noqa: ANN001
    draft(env)
    admin = logged_in(env)
    started = admin.get("/admin/studies/draft/preview", follow_redirects=False)
    assert started.status_code == 303 and started.headers["location"] == "/s/draft"
    page = admin.get("/s/draft")
    assert page.status_code == 200, page.text
    assert "Preview — nothing you do here is stored as data" in page.text
    assert "How people judge driving" in page.text and INTERNAL not in page.text
    joined = join(admin, "draft")  # the page's JS joins with the cookie: the preview resumes
    assert joined.status_code == 200, joined.text
    (preview,) = rows(env, preview=True)
    assert joined.json()["participant_id"] == preview.id
    state = walk_to_learning(admin, joined.json()["token"])
    assert state["step"]["kind"] == "subquery" and state["step"]["options"]["A"]  # real clips
    out = env.client().get("/api/v1/admin/studies/draft", headers=ADMIN).json()
    assert all(bucket["total"] == 0 for bucket in out["counts"].values())
    recruitment = env.client().get("/api/v1/admin/studies/draft/recruitment", headers=ADMIN)
    assert recruitment.json()["admission"]["completed"] == 0
    assert recruitment.json()["admission"]["active"] == 0
    patched = env.client().patch(
        "/api/v1/admin/studies/draft", json={"config": {"n_queries": 3}}, headers=ADMIN
    )
    assert patched.status_code == 200, patched.text  # a consented preview does not lock it
    again = admin.get("/admin/studies/draft/preview", follow_redirects=False)
    assert again.status_code == 303
    (second,) = rows(env, preview=True)  # the earlier preview was deleted
    assert second.id != preview.id
    newcomer = env.client()  # no cookie: a draft stays unknown to participants
    assert newcomer.get("/s/draft").status_code == 404
    assert join(newcomer, "draft").status_code == 404


def test_a_preview_can_walk_a_chosen_condition_of_a_paused_study(env) -> None:  # noqa: ANN001
    draft(env, conditions=[{"name": "fast", "n_queries": 1}, {"name": "slow"}])
    assert env.client().post("/api/v1/admin/studies/draft/open", headers=ADMIN).status_code == 200
    assert env.client().post("/api/v1/admin/studies/draft/pause", headers=ADMIN).status_code == 200
    admin = logged_in(env)
    chosen = admin.get("/admin/studies/draft/preview?condition=slow", follow_redirects=False)
    assert chosen.status_code == 303
    assert [p.condition for p in rows(env, preview=True)] == ["slow"]
    assert admin.get("/s/draft").status_code == 200  # paused, but the preview continues
    unknown = admin.get("/admin/studies/draft/preview?condition=nope", follow_redirects=False)
    assert unknown.status_code == 422 and "nope" in unknown.text and "fast, slow" in unknown.text
    assert [p.condition for p in rows(env, preview=True)] == ["slow"]  # nothing changed
    assert env.client().post("/api/v1/admin/studies/draft/close", headers=ADMIN).status_code == 200
    closed = admin.get("/admin/studies/draft/preview", follow_redirects=False)
    assert closed.status_code == 409 and "closed" in closed.text


def test_previews_older_than_a_day_are_deleted_when_a_preview_starts(env) -> None:  # noqa: ANN001
    draft(env, slug="other")
    first = logged_in(env)
    assert first.get("/admin/studies/other/preview", follow_redirects=False).status_code == 303
    second = logged_in(env)  # another admin session: its preview of the same study is kept
    assert second.get("/admin/studies/other/preview", follow_redirects=False).status_code == 303
    assert len(rows(env, preview=True)) == 2
    old_id = rows(env, preview=True)[0].id
    with env.engine.begin() as conn:
        conn.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == old_id)
            .values(created_at=utcnow() - timedelta(hours=25))
        )
    assert second.get(f"/admin/studies/{SLUG}/preview", follow_redirects=False).status_code == 303
    kept = {p.id for p in rows(env, preview=True)}
    assert old_id not in kept and len(kept) == 2


# --- pilot -----------------------------------------------------------------------------------


def test_the_pilot_link_joins_a_draft_as_a_flagged_pilot_that_does_not_lock(env) -> None:  # noqa: ANN001
    draft(env)
    info = env.client().get("/api/v1/admin/studies/draft/recruitment", headers=ADMIN).json()
    key = info["pilot_url"].rsplit("pilot=", 1)[1]
    pilot = env.client()
    page = pilot.get(f"/s/draft?pilot={key}")
    assert page.status_code == 200 and "Pilot" in page.text and INTERNAL not in page.text
    joined = join(pilot, "draft", params={"pilot": key, "note": "x"})  # what the page's JS sends
    assert joined.status_code == 201, joined.text
    (row,) = rows(env, pilot=True)
    assert row.params == {"note": "x"}  # the secret is not stored
    walk_to_learning(pilot, joined.json()["token"])
    assert pilot.get("/s/draft").status_code == 200  # resumes by cookie without the key
    by_body = join(env.client(), "draft", pilot_key=key)
    assert by_body.status_code == 201 and len(rows(env, pilot=True)) == 2
    out = env.client().get("/api/v1/admin/studies/draft", headers=ADMIN).json()
    assert out["counts"]["pilot"]["total"] == 2 and out["counts"]["real"]["total"] == 0
    patched = env.client().patch(
        "/api/v1/admin/studies/draft", json={"config": {"n_queries": 3}}, headers=ADMIN
    )
    assert patched.status_code == 200, patched.text  # a consented pilot does not lock it


def test_a_wrong_pilot_key_is_403_and_stores_nothing(env) -> None:  # noqa: ANN001
    draft(env)
    before = stored(env)
    client = env.client()
    page = client.get("/s/draft?pilot=guess")
    assert page.status_code == 403 and "pilot link is not valid" in page.text
    assert INTERNAL not in page.text
    for body in ({"params": {"pilot": "guess"}}, {"pilot_key": "guess"}):
        refused = join(client, "draft", **body)
        assert refused.status_code == 403 and "pilot link is not valid" in refused.json()["detail"]
    assert stored(env) == before


def test_a_pilot_may_join_an_open_or_paused_study_but_not_a_closed_one(env) -> None:  # noqa: ANN001
    key = (
        env.client()
        .get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN)
        .json()["config"]["pilot_key"]
    )
    assert join(env.client(), SLUG, pilot_key=key).status_code == 201
    env.client().post(f"/api/v1/admin/studies/{SLUG}/pause", headers=ADMIN)
    assert join(env.client(), SLUG).status_code == 403  # a real newcomer: paused
    assert join(env.client(), SLUG, pilot_key=key).status_code == 201
    env.client().post(f"/api/v1/admin/studies/{SLUG}/close", headers=ADMIN)
    closed = join(env.client(), SLUG, pilot_key=key)
    assert closed.status_code == 410
    assert env.client().get(f"/s/{SLUG}?pilot={key}").status_code == 410
    assert len(rows(env, pilot=True)) == 2


# --- clone -----------------------------------------------------------------------------------


def test_clone_by_the_api_copies_the_configuration_with_a_new_pilot_key(env) -> None:  # noqa: ANN001
    original = draft(env, conditions=[{"name": "a"}], consent_title="Hello")
    client = env.client()
    url = "/api/v1/admin/studies/draft/clone"
    copy = client.post(url, json={"slug": "draft-2", "name": "Second run"}, headers=ADMIN)
    assert copy.status_code == 201, copy.text
    out = copy.json()
    assert out["status"] == "draft" and out["name"] == "Second run"
    assert out["config"]["pilot_key"] != original["config"]["pilot_key"]
    strip = lambda c: {k: v for k, v in c.items() if k != "pilot_key"}  # noqa: E731
    assert strip(out["config"]) == strip(original["config"])
    assert all(bucket["total"] == 0 for bucket in out["counts"].values())
    before = stored(env)
    duplicate = client.post(url, json={"slug": "draft-2", "name": "x"}, headers=ADMIN)
    assert duplicate.status_code == 409 and "draft-2" in duplicate.json()["detail"]
    bad = client.post(url, json={"slug": "Not A Slug", "name": "x"}, headers=ADMIN)
    assert bad.status_code == 422 and "slug" in bad.json()["detail"]
    no_name = client.post(url, json={"slug": "draft-3"}, headers=ADMIN)
    assert no_name.status_code == 422 and "name" in no_name.json()["detail"]
    missing = client.post("/api/v1/admin/studies/nope/clone", json={"slug": "x", "name": "x"},
                          headers=ADMIN)  # fmt: skip
    assert missing.status_code == 404
    assert stored(env) == before


def test_clone_from_the_dashboard_form(env) -> None:  # noqa: ANN001
    admin = logged_in(env)
    token = csrf_of(admin, f"/admin/studies/{SLUG}")
    form = {"csrf_token": token, "new_slug": "again", "name": "Again"}
    done = admin.post(f"/admin/studies/{SLUG}/clone", data=form, follow_redirects=False)
    assert done.status_code == 303 and done.headers["location"] == "/admin/studies/again"
    with make_sessionmaker(env.engine)() as session:
        study = session.scalars(select(Study).where(Study.slug == "again")).one()
        assert study.status == "draft" and study.name == "Again"
        versions = session.scalars(
            select(StudyConfigVersion.version).where(StudyConfigVersion.study_id == study.id)
        ).all()
        assert versions == [1]
    no_csrf = admin.post(f"/admin/studies/{SLUG}/clone", data={"new_slug": "x", "name": "x"})
    assert no_csrf.status_code == 403
    taken = admin.post(f"/admin/studies/{SLUG}/clone", data=form)
    assert taken.status_code == 409 and "again" in taken.text
