"""Closing a study never hides a finished participant's code (issue 27, item 8): those who
finished (done, or screened out) see their page through the cookie and the recruiter link;
everyone else at a closed study is still asked to return it."""

from __future__ import annotations

from sqlalchemy import update

from app.study.db import make_sessionmaker, transaction
from app.study.models import Participant as ParticipantRow
from tests.web.helpers import ADMIN, SLUG, Participant


def _close(env) -> None:  # noqa: ANN001
    assert (
        env.client().post(f"/api/v1/admin/studies/{SLUG}/close", headers=ADMIN).status_code == 200
    )


def _finish(env, participant_id: str, phase: str, code: str | None = None) -> None:  # noqa: ANN001
    """Put a participant at the end of the study (a factory: the path there is tested elsewhere)."""
    with transaction(make_sessionmaker(env.engine)) as session:
        session.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == participant_id)
            .values(phase=phase, completion_code=code)
        )


def _join(client, external_id: str):  # noqa: ANN001, ANN202
    body = {"external_id": external_id, "params": {"PROLIFIC_PID": external_id}}
    return client.post(f"/api/v1/studies/{SLUG}/participants", json=body)


def test_a_finished_participant_sees_the_completion_code_after_the_study_closed(env) -> None:  # noqa: ANN001
    browser = env.client()
    person = Participant(browser, "PID1", PROLIFIC_PID="PID1")
    _finish(env, person.id, "done", "CODE-123")
    _close(env)
    for client in (browser, env.client()):  # the cookie's browser, and another by the link
        page = client.get(f"/s/{SLUG}?PROLIFIC_PID=PID1")
        assert page.status_code == 200, page.text
        assert 'data-study-slug="test"' in page.text and "has closed" not in page.text
        join = _join(client, "PID1")
        assert join.status_code == 200 and join.json()["participant_id"] == person.id
        headers = {"Authorization": f"Bearer {join.json()['token']}"}
        state = client.get("/api/v1/participant/state", headers=headers).json()
        assert state["phase"] == "done" and state["step"]["completion_code"] == "CODE-123"


def test_a_screened_out_participant_sees_the_screen_out_code_after_the_study_closed(
    make_env,  # noqa: ANN001
) -> None:
    env = make_env(screen_out_code="SCREEN-9")
    browser = env.client()
    person = Participant(browser, "PID2", PROLIFIC_PID="PID2")
    _finish(env, person.id, "screened_out")
    _close(env)
    assert browser.get(f"/s/{SLUG}").status_code == 200  # by the cookie alone
    join = _join(env.client(), "PID2")
    assert join.status_code == 200
    headers = {"Authorization": f"Bearer {join.json()['token']}"}
    state = env.client().get("/api/v1/participant/state", headers=headers).json()
    assert state["step"]["kind"] == "screened_out" and state["step"]["code"] == "SCREEN-9"


def test_unfinished_participants_and_newcomers_are_still_asked_to_return_it(env) -> None:  # noqa: ANN001
    browser = env.client()
    person = Participant(browser, "PID3", PROLIFIC_PID="PID3")
    person.to_learning()
    before = env.counts()
    _close(env)
    for client, pid in ((browser, "PID3"), (env.client(), "PID3"), (env.client(), "NEW")):
        page = client.get(f"/s/{SLUG}?PROLIFIC_PID={pid}")
        assert page.status_code == 410 and "This study has closed" in page.text
        join = _join(client, pid)
        assert join.status_code == 410 and "closed" in join.json()["detail"]
    assert env.counts() == before  # nobody was added
