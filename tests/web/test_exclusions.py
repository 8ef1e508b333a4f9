"""The exclusion list API and the data-quality summary, on a real database."""

from __future__ import annotations

from sqlalchemy import select

from app.study.cohort import cohort_filter
from app.study.db import make_sessionmaker
from app.study.models import Exclusion
from app.study.models import Participant as ParticipantRow
from tests.web.helpers import ADMIN, SLUG, Participant

BASE = f"/api/v1/admin/studies/{SLUG}"


def counted_ids(env) -> set[str]:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        return set(session.scalars(select(ParticipantRow.id).where(cohort_filter())))


def test_exclude_list_and_re_include(env) -> None:  # noqa: ANN001
    client = env.client()
    p = Participant(client, "pid-x")
    q = Participant(env.client(), "pid-y")
    assert client.get(f"{BASE}/exclusions", headers=ADMIN).json() == []
    assert counted_ids(env) == {p.id, q.id}

    response = client.post(
        f"{BASE}/exclusions",
        json={"participant_id": p.id, "reason": "  spoke to us  "},
        headers=ADMIN,
    )
    assert response.status_code == 201, response.text
    row = response.json()
    assert (row["participant_id"], row["rule"], row["reason"]) == (p.id, "manual", "spoke to us")
    assert row["external_id"] == "pid-x" and row["kind"] == "real" and row["created_by"] == "admin"
    assert row["created_at"].endswith("+00:00") or "T" in row["created_at"]
    listed = client.get(f"{BASE}/exclusions", headers=ADMIN).json()
    assert [r["participant_id"] for r in listed] == [p.id]
    assert counted_ids(env) == {q.id}  # the cohort rule respects the exclusion

    again = client.post(
        f"{BASE}/exclusions", json={"participant_id": p.id, "reason": "twice"}, headers=ADMIN
    )
    assert again.status_code == 409 and "already excluded" in again.json()["detail"]

    assert client.delete(f"{BASE}/exclusions/{p.id}", headers=ADMIN).status_code == 204
    assert client.get(f"{BASE}/exclusions", headers=ADMIN).json() == []
    assert counted_ids(env) == {p.id, q.id}
    gone = client.delete(f"{BASE}/exclusions/{p.id}", headers=ADMIN)
    assert gone.status_code == 404 and "not excluded" in gone.json()["detail"]


def test_bad_exclusions_change_nothing(make_env, query_db_path) -> None:  # noqa: ANN001
    env = make_env()
    client = env.client()
    p = Participant(client, "pid-z")
    other = client.post(
        "/api/v1/admin/studies",
        json={"slug": "other", "name": "Other", "config": {"query_db": str(query_db_path)}},
        headers=ADMIN,
    )
    assert other.status_code == 201
    before = env.counts()
    cases = [
        ({"participant_id": p.id, "reason": "   "}, 422, "reason"),
        ({"participant_id": p.id, "reason": ""}, 422, "reason"),
        ({"participant_id": "no-such-id", "reason": "x"}, 404, "no participant"),
        ({"participant_id": p.id}, 422, "reason"),
        ({"participant_id": p.id, "reason": "x" * 2001}, 422, "reason"),
    ]
    for body, status, words in cases:
        response = client.post(f"{BASE}/exclusions", json=body, headers=ADMIN)
        assert response.status_code == status, (body, response.text)
        assert words in response.text
    # a participant of another study is not this study's
    response = client.post(
        "/api/v1/admin/studies/other/exclusions",
        json={"participant_id": p.id, "reason": "x"},
        headers=ADMIN,
    )
    assert response.status_code == 404
    assert (
        client.delete(f"/api/v1/admin/studies/other/exclusions/{p.id}", headers=ADMIN).status_code
        == 404
    )
    assert client.get("/api/v1/admin/studies/nope/exclusions", headers=ADMIN).status_code == 404
    assert env.counts() == before


def test_exclusions_need_the_admin(env) -> None:  # noqa: ANN001
    client = env.client()
    p = Participant(client, "pid-a")
    assert client.get(f"{BASE}/exclusions").status_code == 401
    response = client.post(
        f"{BASE}/exclusions", json={"participant_id": p.id, "reason": "x"}, headers=p.headers
    )
    assert response.status_code == 403
    assert env.count(Exclusion) == 0


def test_quality_summary_lists_flags_exclusions_and_pass_rates(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, attention_fail="flag", comprehension_check="on")
    client = env.client()
    people = []
    for i, right in enumerate((True, False)):
        p = Participant(env.client(), f"pid-{i}")
        p.ok("consent", {"agree": True})
        step = p.state()["step"]
        answers = {
            q["id"]: ("continuations", "ride", "yes")[n]
            for n, q in enumerate(step["comprehension"]["questions"])
        }
        p.ok("comprehension", {"attempt": 0, "answers": answers, "rt_ms": 3000})
        p.ok("advance", {"choice": "A", "rt_ms": 900})
        p.answer_current()
        step = p.answer_current()["step"]
        with make_sessionmaker(env.engine)() as session:
            from app.study.models import CheckAnswer

            expected = session.scalars(
                select(CheckAnswer.expected).where(
                    CheckAnswer.participant_id == p.id, CheckAnswer.kind == "attention"
                )
            ).one()
        choice = expected if right else ("B" if expected == "A" else "A")
        p.ok("checks", {"check_index": 0, "choice": choice, "rt_ms": 800})
        people.append(p)
    data = client.get(f"{BASE}/quality", headers=ADMIN).json()
    assert data["checks"]["attention"] == [
        {"check_index": 0, "answered": 2, "passed": 1, "pass_rate": 0.5}
    ]
    assert data["checks"]["comprehension"] == {
        "answered": 2,
        "passed_first_attempt": 2,
        "passed": 2,
        "pass_rate": 1.0,
    }
    (flagged,) = data["flagged"]
    assert flagged["participant_id"] == people[1].id
    assert [f["flag"] for f in flagged["flags"]] == ["attention_check"]
    (excluded,) = data["exclusions"]
    assert excluded["rule"] == "attention_check" and excluded["created_by"] == "rule"


def answer_all(p: Participant, n_queries: int, choice_of) -> dict:  # noqa: ANN001
    """Answer every sub-query (choice_of(step) picks the option); the state after the last."""
    state = p.state()
    for _ in range(2 * n_queries):
        step = state["step"]
        body = {
            "query_index": step["query_index"],
            "subquery": step["subquery"],
            "choice": choice_of(step),
            "rt_ms": 900,
        }
        state = p.ok("answers", body)
        state = p.state() if state["step"]["kind"] == "preparing" else state
    return state


def test_flags_are_shown_unless_flags_exclude_makes_them_exclusions(make_env) -> None:  # noqa: ANN001
    for exclude in ("no", "yes"):
        env = make_env(n_queries=3, flags_exclude=exclude)
        p = Participant(env.client(), "pid-left")
        p.to_learning()
        state = answer_all(p, 3, lambda step: step["left"])  # always the left option
        assert state["phase"] == "rating"
        with make_sessionmaker(env.engine)() as session:
            row = session.get(ParticipantRow, p.id)
            assert [f["flag"] for f in row.flags] == ["same_side"]
            assert "100% of 6 answers on the left" in row.flags[0]["detail"]
            excluded = session.scalars(
                select(Exclusion).where(Exclusion.participant_id == p.id)
            ).all()
        if exclude == "no":
            assert excluded == []
        else:
            assert [(e.rule, e.created_by) for e in excluded] == [("same_side", "rule")]


def test_rating_events_are_stored_and_bounded(env) -> None:  # noqa: ANN001
    from app.study.models import RatingItem

    p = Participant(env.client(), "pid-r")
    p.to_learning()
    state = answer_all(p, 2, lambda step: "AB"[step["subquery"] % 2])
    assert state["phase"] == "rating"
    step = p.state()["step"]
    ratings = {clip["id"]: 4 for clip in step["clips"]}
    body = {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 9000}
    before = env.counts()
    big = p.post("ratings", {**body, "events": [{"type": "x", "pad": "y" * 2000}] * 40})
    assert big.status_code == 422 and "events" in big.text
    assert env.counts() == before
    events = [{"type": "hidden", "t_ms": 10}, {"type": "visible", "t_ms": 4000}]
    events += [{"type": "watched", "clip": clip["id"], "ms": 5000} for clip in step["clips"]]
    assert p.ok("ratings", {**body, "events": events})["phase"] == "done"
    with make_sessionmaker(env.engine)() as session:
        (item,) = session.scalars(select(RatingItem).where(RatingItem.participant_id == p.id)).all()
        assert item.events == events
