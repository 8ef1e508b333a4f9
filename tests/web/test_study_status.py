"""Paused and closed studies as participants see them (issue 11, item 4): those already in a
paused study continue (page, rejoin, API); new arrivals, and everyone at a closed study, get a
participant-facing page or message instead of a developer 404."""

from __future__ import annotations

from tests.web.helpers import ADMIN, SLUG, Participant


def _set(env, action: str) -> None:  # noqa: ANN001
    assert (
        env.client().post(f"/api/v1/admin/studies/{SLUG}/{action}", headers=ADMIN).status_code
        == 200
    )


def test_participants_already_in_a_paused_study_continue(env) -> None:  # noqa: ANN001
    browser = env.client()
    person = Participant(browser, "PID1", PROLIFIC_PID="PID1")
    person.to_learning()
    _set(env, "pause")
    page = browser.get(f"/s/{SLUG}?PROLIFIC_PID=PID1")  # a reload: the study's cookie
    assert page.status_code == 200 and 'data-study-slug="test"' in page.text
    other_browser = env.client()  # no cookie, but the recruiter link: the JS rejoins
    assert other_browser.get(f"/s/{SLUG}?PROLIFIC_PID=PID1").status_code == 200
    rejoin = Participant(other_browser, "PID1", PROLIFIC_PID="PID1")
    assert rejoin.join.status_code == 200 and rejoin.id == person.id
    assert person.answer_current()["step"]["kind"] == "subquery"


def test_new_arrivals_at_a_paused_study_are_told_to_come_back(env) -> None:  # noqa: ANN001
    _set(env, "pause")
    client = env.client()
    page = client.get(f"/s/{SLUG}")
    assert page.status_code == 403
    assert "This study is paused" in page.text and "come back later" in page.text
    assert "Page not found" not in page.text
    join = client.post(f"/api/v1/studies/{SLUG}/participants", json={"external_id": "new"})
    assert join.status_code == 403 and "come back later" in join.json()["detail"]
    _set(env, "open")
    assert Participant(client, "new").join.status_code == 201


def test_everyone_at_a_closed_study_is_asked_to_return_it(env) -> None:  # noqa: ANN001
    browser = env.client()
    person = Participant(browser, "PID1")
    _set(env, "close")
    for client in (browser, env.client()):
        page = client.get(f"/s/{SLUG}?PROLIFIC_PID=PID1")
        assert page.status_code == 410
        assert "This study has closed" in page.text and "return it" in page.text
        join = client.post(f"/api/v1/studies/{SLUG}/participants", json={"external_id": "PID1"})
        assert join.status_code == 410 and "closed" in join.json()["detail"]
    assert person.get().status_code == 200  # the API still answers the token (e.g. the code)


def test_draft_and_unknown_studies_stay_404(env, query_db_path) -> None:  # noqa: ANN001
    client = env.client()
    body = {"slug": "draft", "name": "Draft", "config": {"query_db": str(query_db_path)}}
    assert client.post("/api/v1/admin/studies", json=body, headers=ADMIN).status_code == 201
    for slug in ("draft", "nope"):
        assert client.get(f"/s/{slug}").status_code == 404
        join = client.post(f"/api/v1/studies/{slug}/participants", json={})
        assert join.status_code == 404
