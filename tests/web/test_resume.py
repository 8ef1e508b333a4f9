"""A reload (a new client with the same recruiter id) resumes the same participant and step."""

from __future__ import annotations

from tests.web.helpers import SLUG, Participant


def reload_and_check(env, p: Participant) -> Participant:
    """Join again from a fresh browser; assert the same participant and pending step."""
    expected = p.state()
    again = Participant(env.client(), "pid-r", PROLIFIC_PID="pid-r")
    assert again.join.status_code == 200 and again.id == p.id
    assert again.state() == expected
    return again


def test_resume_after_a_reload_at_every_phase(env):
    p = Participant(env.client(), "pid-r", PROLIFIC_PID="pid-r")
    assert p.join.status_code == 201
    p = reload_and_check(env, p)  # consent
    p.ok("consent", {"agree": True})
    p = reload_and_check(env, p)  # instructions
    p.ok("advance", {})
    p = reload_and_check(env, p)  # practice
    p.ok("advance", {"choice": "A", "rt_ms": 10})
    p = reload_and_check(env, p)  # learning, query 0 sub-query 1
    p.answer_current("B")
    p = reload_and_check(env, p)  # learning, query 0 sub-query 2
    p.answer_current("A")
    p = reload_and_check(env, p)  # learning, query 1
    p.answer_current("A")
    p.answer_current("A")
    assert p.state()["phase"] == "rating"
    p = reload_and_check(env, p)  # rating
    p.rate_current(2)
    p = reload_and_check(env, p)  # done
    assert p.state()["phase"] == "done"
    assert env.counts()["participants"] == 1


def test_declined_is_resumed_too(env):
    p = Participant(env.client(), "pid-r")
    p.ok("consent", {"agree": False})
    again = Participant(env.client(), "pid-r")
    assert again.id == p.id and again.state()["phase"] == "declined"


def test_the_old_token_keeps_working_after_a_resume_elsewhere(env):
    first = Participant(env.client(), "pid-r")
    second = Participant(env.client(), "pid-r")
    assert first.headers != second.headers
    first.ok("consent", {"agree": True})
    assert second.state()["phase"] == "instructions"


def test_without_external_id_the_cookie_resumes_and_a_new_browser_starts_over(env):
    client = env.client()
    joined = client.post(f"/api/v1/studies/{SLUG}/participants", json={"params": {}})
    assert joined.status_code == 201
    again = client.post(f"/api/v1/studies/{SLUG}/participants", json={"params": {}})
    assert again.status_code == 200 and again.json() == joined.json()
    other = env.client().post(f"/api/v1/studies/{SLUG}/participants", json={})
    assert (
        other.status_code == 201
        and other.json()["participant_id"] != joined.json()["participant_id"]
    )
