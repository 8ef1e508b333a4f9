"""Idempotent and conflicting answers, out-of-turn and malformed requests, token isolation."""

from __future__ import annotations

import pytest

from tests.web.helpers import SLUG, Participant, answer_body


def test_resending_an_answer_returns_the_same_state_and_stores_nothing(env):
    p = Participant(env.client())
    step = p.to_learning()["step"]
    first = p.ok("answers", answer_body(step, "B"))
    before = env.counts()
    again = p.ok("answers", answer_body(step, "B"))
    assert again == first and env.counts() == before
    # the resend of the last sub-query of a query (the one that triggers the update)
    step = first["step"]
    after_query = p.ok("answers", answer_body(step, "A"))
    before = env.counts()
    assert p.ok("answers", answer_body(step, "A")) == after_query
    assert env.counts() == before


def test_a_different_answer_to_an_answered_subquery_is_409(env):
    p = Participant(env.client())
    step = p.to_learning()["step"]
    state, before = p.ok("answers", answer_body(step, "A")), env.counts()
    response = p.post("answers", answer_body(step, "B"))
    assert response.status_code == 409 and "answered A" in response.json()["detail"]
    assert env.counts() == before and p.state() == state


def test_an_empty_advance_at_the_practice_says_what_is_missing(env):  # noqa: ANN001
    """Issue 11: ``advance {}`` at the practice step was a 200 that changed nothing."""
    p = Participant(env.client())
    p.ok("consent", {"agree": True})
    assert p.ok("advance", {})["phase"] == "practice"
    response = p.post("advance", {})
    assert response.status_code == 422, response.text
    assert '"choice"' in response.json()["detail"] and "rt_ms" in response.json()["detail"]
    assert p.state()["phase"] == "practice" and env.counts()["practice_answers"] == 0
    p.ok("advance", {"choice": "A", "rt_ms": 900})
    assert p.ok("advance", {})["phase"] == "learning"  # a late resend: the state, unchanged


@pytest.mark.parametrize(
    "change",
    [{"subquery": 2}, {"query_index": 1}, {"query_index": 7, "subquery": 1}, {"subquery": 9}],
)
def test_an_answer_to_a_subquery_that_is_not_current_is_409(env, change):
    p = Participant(env.client())
    state = p.to_learning()
    before = env.counts()
    response = p.post("answers", {**answer_body(state["step"]), **change})
    assert response.status_code == 409 and "not the current" in response.json()["detail"]
    assert env.counts() == before and p.state() == state


def test_actions_out_of_phase_are_409_and_store_nothing(env):
    p = Participant(env.client())
    answer = {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 5}
    rating = {"item_index": 0, "ratings": {"x": 3}, "rt_ms": 5}
    before = env.counts()
    assert p.post("answers", answer).status_code == 409  # in consent
    assert p.post("advance", {}).status_code == 409  # consent not given
    p.ok("consent", {"agree": True})
    assert p.post("advance", {"choice": "A", "rt_ms": 3}).status_code == 409  # practice not shown
    assert p.post("consent", {"agree": False}).status_code == 409  # consent already given
    p.to_learning()
    assert p.post("ratings", rating).status_code == 409  # rating before learning ends
    assert p.post("advance", {"choice": "B", "rt_ms": 1}).status_code == 409  # practice was A
    counts = env.counts()
    assert counts["ratings"] == counts["rating_items"] == 0
    assert counts["practice_answers"] == 1 and before["practice_answers"] == 0


@pytest.mark.parametrize(
    "body",
    [
        {"query_index": 0, "subquery": 1, "choice": "C", "rt_ms": 5},
        {"query_index": 0, "subquery": 1, "choice": "A"},
        {"query_index": "0", "subquery": 1, "choice": "A", "rt_ms": 5},
        {"query_index": -1, "subquery": 1, "choice": "A", "rt_ms": 5},
        {"query_index": 0, "subquery": 0, "choice": "A", "rt_ms": 5},
        {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": -4},
        {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 5, "events": "no"},
        {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 5, "events": ["x" * 70_000]},
        [1, 2],
        "not json",
    ],
)
def test_malformed_answers_are_422_and_store_nothing(env, body):
    p = Participant(env.client())
    state = p.to_learning()
    before = env.counts()
    if body == "not json":
        response = p.client.post("/api/v1/participant/answers", content=b"{nope", headers=p.headers)
    else:
        response = p.post("answers", body)
    assert response.status_code == 422
    assert isinstance(response.json()["detail"], str) and response.json()["detail"]
    assert env.counts() == before and p.state() == state


def test_malformed_ratings_and_consent_are_422(env):
    p = Participant(env.client())
    assert p.post("consent", {"agree": "yes"}).status_code == 422
    assert p.post("consent", {}).status_code == 422
    p.to_learning()
    for _ in range(4):
        p.answer_current("B")
    state = p.state()  # (read again while the rating item is planned in the background)
    step = state["step"]
    ids = [clip["id"] for clip in step["clips"]]
    before = env.counts()
    bad = [
        {i: 4 for i in ids[:-1]},  # one clip not rated
        {**{i: 4 for i in ids}, "other": 4},  # an unknown clip
        {**{i: 4 for i in ids}, ids[0]: 8},  # out of the scale
        {**{i: 4 for i in ids}, ids[0]: 0},
        {**{i: 4 for i in ids}, ids[0]: 3.5},
    ]
    for ratings in bad:
        response = p.post("ratings", {"item_index": 0, "ratings": ratings, "rt_ms": 10})
        assert response.status_code == 422, ratings
    wrong_item = p.post("ratings", {"item_index": 1, "ratings": {i: 4 for i in ids}, "rt_ms": 1})
    assert wrong_item.status_code == 409
    assert env.counts() == before
    done = p.ok("ratings", {"item_index": 0, "ratings": {i: 4 for i in ids}, "rt_ms": 10})
    assert done["phase"] == "done"
    resend = p.ok("ratings", {"item_index": 0, "ratings": {i: 4 for i in ids}, "rt_ms": 10})
    assert resend == done
    changed = p.post("ratings", {"item_index": 0, "ratings": {i: 5 for i in ids}, "rt_ms": 10})
    assert changed.status_code == 409 and env.counts()["ratings"] == 5


def test_a_token_reads_and_writes_only_its_own_participant(env):
    alice, bob = Participant(env.client(), "alice"), Participant(env.client(), "bob")
    alice_state = alice.to_learning()
    bob_state = bob.state()
    assert bob_state["phase"] == "consent" and alice.state()["phase"] == "learning"
    # bob's token cannot answer alice's sub-query; bob is still in consent
    assert bob.post("answers", answer_body(alice_state["step"])).status_code == 409
    assert alice.state() == alice_state and bob.state() == bob_state
    assert alice.id != bob.id


def test_requests_without_a_valid_token_are_401(env):
    client = env.client()
    assert client.get("/api/v1/participant/state").status_code == 401
    bad = {"Authorization": "Bearer not-a-token"}
    assert client.get("/api/v1/participant/state", headers=bad).status_code == 401
    response = client.post("/api/v1/participant/consent", json={"agree": True}, headers=bad)
    assert response.status_code == 401 and response.json()["detail"]
    assert env.counts()["participants"] == 0


def test_the_cookie_authenticates_without_a_bearer_header(env):
    client = env.client()
    joined = client.post(f"/api/v1/studies/{SLUG}/participants", json={})
    assert joined.status_code == 201
    assert client.post("/api/v1/participant/consent", json={"agree": True}).status_code == 200
    assert client.get("/api/v1/participant/state").json()["phase"] == "instructions"
