"""Recruitment through the real app: the panel and its JSON twin, a full study, quotas, the
time limit, and participant pages that show the public title and never the internal name."""

from __future__ import annotations

from dataclasses import replace
from datetime import timedelta

from fastapi.testclient import TestClient
from sqlalchemy import select, update

from app.study.config import StudyConfig
from app.study.db import make_sessionmaker
from app.study.models import Exclusion, utcnow
from app.study.models import Participant as ParticipantRow
from app.study.session import recruitment
from app.web.app import create_app
from tests.web.helpers import ADMIN, SLUG, Participant
from tests.web.test_preview_pilot import INTERNAL, logged_in, stored

FAST = {"n_ratings": 0}  # learning only: a participant completes in two queries


def complete(p: Participant) -> dict:
    """Take a joined participant through the study (N = 2, no rating items)."""
    state = p.to_learning()
    while state["phase"] == "learning":
        state = p.answer_current("A")
    assert state["phase"] == "done", state
    return state


def info(env) -> dict:  # noqa: ANN001
    response = env.client().get(f"/api/v1/admin/studies/{SLUG}/recruitment", headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def rename(env, name: str, **config: object) -> None:  # noqa: ANN001
    body = {"name": name, "config": config} if config else {"name": name}
    assert (
        env.client().patch(f"/api/v1/admin/studies/{SLUG}", json=body, headers=ADMIN).status_code
        == 200
    )


def test_the_recruitment_json_has_the_links_and_codes_to_paste(make_env) -> None:  # noqa: ANN001
    env = make_env(completion_code="C0DE42", redirect_url="https://app.prolific.com/c?cc={code}")
    out = info(env)
    base = "http://testserver/s/test"
    assert out["prolific_url"] == (
        f"{base}?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&STUDY_ID={{{{%STUDY_ID%}}}}"
        "&SESSION_ID={{%SESSION_ID%}}"
    )
    assert "{{%PROLIFIC_PID%}}" in out["prolific_url"]
    assert out["mturk"]["external_question_url"] == base
    assert {"workerId", "assignmentId", "hitId"} <= set(out["mturk"]["appended"])
    assert out["completion_code"] == "C0DE42" and out["redirect_url"].endswith("cc={code}")
    assert out["pilot_url"].startswith(f"{base}?pilot=") and len(out["pilot_url"]) > len(base) + 27
    assert out["preview_url"] == f"/admin/studies/{SLUG}/preview"
    assert out["admission"] == {
        "target_size": 0, "completed": 0, "active": 0, "full": False, "conditions": [],
    }  # fmt: skip
    assert out["time_estimate"]["source"] == "configuration" and out["max_minutes"] == 120
    assert env.client().get(f"/api/v1/admin/studies/{SLUG}/recruitment").status_code == 401


def test_the_study_page_shows_the_recruitment_panel(env) -> None:  # noqa: ANN001
    admin = logged_in(env)
    page = admin.get(f"/admin/studies/{SLUG}")
    assert page.status_code == 200, page.text
    text = page.text
    assert "PROLIFIC_PID={{%PROLIFIC_PID%}}&amp;STUDY_ID={{%STUDY_ID%}}" in text
    assert 'data-copy="prolific-url"' in text and "/static/js/admin-recruitment.js" in text
    assert f"/admin/studies/{SLUG}/preview" in text and "?pilot=" in text
    assert 'action="/admin/studies/test/clone"' in text


def test_a_full_study_turns_newcomers_away_and_lets_its_participants_finish(make_env) -> None:  # noqa: ANN001
    env = make_env(target_size=1, **FAST)
    first = Participant(env.client(), "P1")  # active: holds the one place
    before = stored(env)
    newcomer = env.client()
    refused = newcomer.post(f"/api/v1/studies/{SLUG}/participants", json={"external_id": "P2"})
    assert (
        refused.status_code == 403 and "all the participants it needs" in refused.json()["detail"]
    )
    page = newcomer.get(f"/s/{SLUG}?PROLIFIC_PID=P2")
    assert page.status_code == 403 and "This study is full" in page.text
    assert stored(env) == before  # nothing stored for the refused newcomer
    assert first.client.get(f"/s/{SLUG}?PROLIFIC_PID=P1").status_code == 200
    complete(first)
    out = info(env)["admission"]
    assert (out["completed"], out["active"], out["full"]) == (1, 0, True)
    again = env.client().post(f"/api/v1/studies/{SLUG}/participants", json={})
    assert again.status_code == 403
    assert (
        first.client.post(  # the one who finished resumes (sees their code)
            f"/api/v1/studies/{SLUG}/participants", json={"external_id": "P1"}
        ).status_code
        == 200
    )
    rename(env, "Still internal", target_size=2)  # a larger target: allowed after the start
    assert Participant(env.client(), "P3").join.status_code == 201


def test_quotas_fill_each_condition_then_the_study(make_env) -> None:  # noqa: ANN001
    env = make_env(conditions=[{"name": "a", "quota": 1}, {"name": "b", "quota": 1}], **FAST)
    one, two = Participant(env.client()), Participant(env.client())
    with make_sessionmaker(env.engine)() as session:
        got = {session.get(ParticipantRow, p.id).condition for p in (one, two)}
    assert got == {"a", "b"}  # the second goes to the condition not at its quota
    third = env.client().post(f"/api/v1/studies/{SLUG}/participants", json={})
    assert third.status_code == 403
    out = info(env)["admission"]
    assert out["full"] and [c["quota"] for c in out["conditions"]] == [1, 1]


def test_a_session_past_the_time_limit_is_timed_out_excluded_and_told(make_env) -> None:  # noqa: ANN001
    env = make_env(max_minutes=1)
    p = Participant(env.client(), "SLOW")
    p.ok("consent", {"agree": True})
    with env.engine.begin() as conn:
        conn.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == p.id)
            .values(created_at=utcnow() - timedelta(minutes=2))
        )
    response = p.get()
    assert response.status_code == 410 and "time for this study has run out" in response.text
    with make_sessionmaker(env.engine)() as session:
        assert session.get(ParticipantRow, p.id).phase == "timed_out"  # kept
        (row,) = session.scalars(select(Exclusion)).all()
        assert row.rule == "timed_out" and "1 minutes" in row.reason
    assert p.post("answers", {}).status_code in (410, 422)
    page = p.client.get(f"/s/{SLUG}")
    assert page.status_code == 410 and "Your time for this study has run out" in page.text


def test_the_consent_page_gives_the_estimated_minutes(env) -> None:  # noqa: ANN001
    p = Participant(env.client())
    text = p.state()["step"]["text"]
    config = StudyConfig(**{k: v for k, v in info_config(env).items() if k != "extra"})
    minutes = recruitment.time_estimate_minutes(config)
    assert f"It takes about {minutes} minutes" in text and "{minutes}" not in text


def info_config(env) -> dict:  # noqa: ANN001
    return env.client().get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN).json()["config"]


def test_participants_see_the_public_title_and_never_the_internal_name(make_env) -> None:  # noqa: ANN001
    env = make_env(target_size=1, max_minutes=1, **FAST)
    rename(env, INTERNAL, public_title="Judging cars")
    seen: list[str] = []

    def look(response) -> None:  # noqa: ANN001
        seen.append(response.text)

    client = env.client()
    for path in ("/", f"/s/{SLUG}", "/api/v1/studies", f"/api/v1/studies/{SLUG}", "/s/nope",
                 f"/s/{SLUG}?pilot=wrong"):  # fmt: skip
        look(client.get(path))
    assert "Judging cars" in seen[1] and "<title>Judging cars</title>" in seen[1]
    assert env.client().get(f"/api/v1/studies/{SLUG}").json()["title"] == "Judging cars"
    p = Participant(client, "A")
    look(p.join)
    look(p.get())
    look(env.client().get(f"/s/{SLUG}"))  # full
    look(env.client().post(f"/api/v1/studies/{SLUG}/participants", json={}))
    with env.engine.begin() as conn:
        conn.execute(update(ParticipantRow).values(created_at=utcnow() - timedelta(minutes=5)))
    look(p.get())  # timed out
    look(client.get(f"/s/{SLUG}"))
    for action in ("pause", "close"):
        env.client().post(f"/api/v1/admin/studies/{SLUG}/{action}", headers=ADMIN)
        look(env.client().get(f"/s/{SLUG}"))
        look(env.client().post(f"/api/v1/studies/{SLUG}/participants", json={}))
    assert "This study is full" in seen[8] and "Your time" in seen[11]
    assert "This study is paused" in seen[12] and "This study has closed" in seen[14]
    for text in seen:
        assert INTERNAL not in text
    assert sum("Judging cars" in text for text in seen) >= 6


def test_the_public_index_lists_public_titles_when_switched_on(env) -> None:  # noqa: ANN001
    rename(env, INTERNAL, public_title="Judging cars")
    app = create_app(replace(env.app.state.settings, public_index=True))
    with TestClient(app) as client:
        assert client.get("/api/v1/studies").json() == [{"slug": SLUG, "title": "Judging cars"}]
        index = client.get("/")
        assert "Judging cars" in index.text and f"/s/{SLUG}" in index.text
        assert INTERNAL not in index.text
    off = env.client()
    neutral = off.get("/")
    assert neutral.status_code == 200 and f"/s/{SLUG}" not in neutral.text
    assert "Judging cars" not in neutral.text and "link you were given" in neutral.text
    listed = off.get("/api/v1/studies")
    assert listed.status_code == 404 and "study link" in listed.json()["detail"]
