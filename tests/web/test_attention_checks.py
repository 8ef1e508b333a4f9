"""Attention checks among the queries, through the participant API on a real database."""

from __future__ import annotations

import pytest
from sqlalchemy import select, update

from app.driving.querydb import build_query_database
from app.study.config import StudyConfig
from app.study.db import make_sessionmaker, transaction
from app.study.errors import BadInputError
from app.study.models import CheckAnswer, Exclusion, PosteriorSnapshot, ShownSubquery
from app.study.models import Participant as ParticipantRow
from app.study.session import checks
from tests.web.conftest import create_open_study
from tests.web.helpers import ADMIN, Participant, dry_run


def rows(env, model, **where) -> list:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        return list(session.scalars(select(model).filter_by(**where)))


def answer_query(p: Participant, choice: str = "A") -> dict:
    """Answer both sub-queries of the current query; the state after the second."""
    p.answer_current(choice)
    return p.answer_current(choice)


def check_body(step: dict, choice: str, **extra: object) -> dict:
    events = [
        {"type": "shown", "t_ms": 0, "speed": 1},
        {"type": "hidden", "t_ms": 100},
        {"type": "visible", "t_ms": 600},
        {"type": "watched", "clip": "A", "ms": 5000},
        {"type": "watched", "clip": "B", "ms": 5000},
        {"type": "choose", "t_ms": 11_000, "option": choice},
    ]
    return {
        "check_index": step["check_index"],
        "choice": choice,
        "rt_ms": 1200,
        "events": events,
        **extra,
    }


def expected_of(env, participant_id: str, index: int = 0) -> str:  # noqa: ANN001
    (row,) = rows(
        env, CheckAnswer, participant_id=participant_id, kind="attention", check_index=index
    )
    return row.expected


def test_placement_is_even_and_inside_the_queries() -> None:
    assert checks.attention_placements(10, 0) == []
    assert checks.attention_placements(10, 1) == [5]
    assert checks.attention_placements(10, 3) == [2, 5, 7]
    assert checks.attention_placements(2, 1) == [1]
    assert checks.attention_placements(3, 4) == [1, 1, 1, 2]  # more checks than gaps: shared
    assert checks.attention_placements(1, 2) == []


def test_a_check_is_shown_after_its_query_and_blocks_the_next_subquery(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, n_queries=2)
    p = Participant(env.client(), "pid-check")
    p.to_learning()
    state = answer_query(p)
    step = state["step"]
    assert state["phase"] == "learning" and step["kind"] == "check"
    assert step["check_index"] == 0 and step["question"] == checks.ROAD_QUESTION
    assert step["left"] in "AB" and set(step["options"]) == {"A", "B"}
    expected = expected_of(env, p.id)
    db_query, node = map(int, step["options"]["A"]["id"].split(":")[:2])
    assert step["options"]["B"]["id"].startswith(f"{db_query}:{node + 1}")
    assert step["context"]["id"] == f"{db_query}:{(node - 1) // 2}"
    # the drifting option is the check's deep drift, the other the database's clip
    assert step["options"][expected]["id"].endswith(":check")
    manoeuvres = {o: c["manoeuvre"] for o, c in step["options"].items()}
    assert manoeuvres[expected] == "drift_shoulder"
    assert manoeuvres["B" if expected == "A" else "A"] in checks.LANE_KEEPING
    (row,) = rows(env, CheckAnswer, participant_id=p.id)
    assert (row.after_query, row.db_query, row.answer) == (1, db_query, None)
    assert row.shown["left"] == step["left"] and row.shown["question"] == step["question"]
    assert p.state()["step"] == step  # reading again shows the same check, stored once
    assert len(rows(env, CheckAnswer, participant_id=p.id)) == 1

    # the next query's sub-query cannot be answered while the check is due
    pending = rows(env, ShownSubquery, participant_id=p.id, query_index=1, subquery=1)
    body = {"query_index": 1, "subquery": 1, "choice": "A", "rt_ms": 900}
    if pending:
        response = p.post("answers", body)
        assert response.status_code == 409 and "attention check 0" in response.json()["detail"]
    before = env.counts()
    for bad, status in (
        ({"check_index": 1}, 409),  # not the due one
        ({"choice": "C"}, 422),
        ({"rt_ms": -5}, 422),
        ({"events": [{"x": "y" * 1000}] * 100}, 422),  # above MAX_EVENTS_BYTES
    ):
        response = p.post("checks", {**check_body(step, expected), **bad})
        assert response.status_code == status, (bad, response.text)
    assert env.counts() == before

    state = p.ok("checks", check_body(step, expected))
    assert state["step"]["kind"] == "subquery" and state["step"]["query_index"] == 1
    (row,) = rows(env, CheckAnswer, participant_id=p.id)
    assert row.passed is True and row.answer == expected and row.rt_ms == 1200
    assert row.events[1] == {"type": "hidden", "t_ms": 100} and row.answered_at is not None
    assert p.ok("checks", check_body(step, expected))["step"]["kind"] == "subquery"  # resend
    other = "B" if expected == "A" else "A"
    response = p.post("checks", check_body(step, other))
    assert response.status_code == 409 and "was answered" in response.json()["detail"]
    assert not rows(env, Exclusion)
    state = answer_query(p)
    assert state["phase"] == "rating"


def test_a_failed_check_screens_out_with_the_code_and_link(make_env) -> None:  # noqa: ANN001
    env = make_env(
        attention_checks=1,
        screen_out_code="SCRN01",
        screen_out_url="https://app.prolific.com/submissions/complete?cc={code}",
    )
    p = Participant(env.client(), "pid-fail")
    p.to_learning()
    step = answer_query(p)["step"]
    wrong = "B" if expected_of(env, p.id) == "A" else "A"
    state = p.ok("checks", check_body(step, wrong))
    assert state["phase"] == "screened_out"
    shown = state["step"]
    assert shown["kind"] == "screened_out" and shown["code"] == "SCRN01"
    assert shown["url"] == "https://app.prolific.com/submissions/complete?cc=SCRN01"
    assert "return" not in shown["text"].lower()  # what to do next is the instruction's
    assert shown["recruiter"] is None and "Keep this code" in shown["instruction"]
    assert "Test study" not in str(state)  # the internal name is never shown
    (exclusion,) = rows(env, Exclusion, participant_id=p.id)
    assert exclusion.rule == "attention_check" and wrong in exclusion.reason
    assert exclusion.created_by == "rule"
    (row,) = rows(env, CheckAnswer, participant_id=p.id)
    assert row.passed is False
    assert p.get().json()["step"] == shown  # a reload shows the same page
    for path, body in (
        ("answers", {"query_index": 1, "subquery": 1, "choice": "A", "rt_ms": 9}),
        ("advance", {}),
        ("checks", check_body(step, "A" if wrong == "B" else "B")),
    ):
        assert p.post(path, body).status_code == 409, path


def test_flag_rule_lets_the_session_go_on_flagged_and_excluded(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, attention_fail="flag")
    p = Participant(env.client(), "pid-flag")
    p.to_learning()
    step = answer_query(p)["step"]
    wrong = "B" if expected_of(env, p.id) == "A" else "A"
    state = p.ok("checks", check_body(step, wrong))
    assert state["phase"] == "learning" and state["step"]["kind"] == "subquery"
    (row,) = rows(env, ParticipantRow, id=p.id)
    assert [f["flag"] for f in row.flags] == ["attention_check"]
    assert row.flags[0]["at"] and "after 1 query)" in row.flags[0]["detail"]
    (exclusion,) = rows(env, Exclusion, participant_id=p.id)
    assert exclusion.rule == "attention_check"
    assert answer_query(p)["phase"] == "rating"


def test_participants_see_different_checks_drawn_from_their_seed(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1)
    seen = set()
    for i in range(12):  # the test database has 3 visible drift pairs, so 6 (pair, side)s
        p = Participant(env.client(), f"pid-{i}")
        p.to_learning()
        step = answer_query(p)["step"]
        seen.add((step["options"]["A"]["id"], step["left"]))
    assert len(seen) >= 3


def test_a_check_never_enters_the_posterior(make_env) -> None:  # noqa: ANN001
    """The posterior after N queries is bit for bit that of a twin without checks."""
    samples = []
    for count in (2, 0):
        env = make_env(attention_checks=count, n_queries=3)
        p = Participant(env.client(), "twin")
        with transaction(make_sessionmaker(env.engine)) as session:
            session.execute(
                update(ParticipantRow).where(ParticipantRow.id == p.id).values(seed=12345)
            )
        p.to_learning()
        for q in range(3):
            state = answer_query(p, "AB"[q % 2])
            while state["step"]["kind"] == "check":
                expected = expected_of(env, p.id, state["step"]["check_index"])
                state = p.ok("checks", check_body(state["step"], expected))
        assert state["phase"] == "rating"
        assert len(rows(env, CheckAnswer, participant_id=p.id)) == count
        (snap,) = rows(env, PosteriorSnapshot, participant_id=p.id, iteration=3)
        answers = rows(env, ShownSubquery, participant_id=p.id)
        samples.append((snap.samples, snap.weights, [(a.db_query, a.choice) for a in answers]))
    assert samples[0] == samples[1]


def test_saving_checks_without_a_suitable_query_database_is_a_422(
    make_env,
    tmp_path,
    query_db_path,  # noqa: ANN001
) -> None:
    flat = tmp_path / "no-drift.npz"
    build_query_database(40, 2, 0, drift_fraction=0.0).save(flat)
    env = make_env()
    client = env.client()
    body = {
        "slug": "nodrift",
        "name": "No drift",
        "config": {"query_db": str(flat), "attention_checks": 2},
    }
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 422, response.text
    assert "attention_checks" in response.text and "drift_shoulder" in response.text
    body["config"]["attention_checks"] = 0
    assert client.post("/api/v1/admin/studies", json=body, headers=ADMIN).status_code == 201
    body = {
        "slug": "one",
        "name": "One",
        "config": {"query_db": str(query_db_path), "attention_checks": 1, "n_queries": 1},
    }
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 422 and "Hierarchical queries N of at least 2" in response.text
    with (
        pytest.raises(BadInputError) as caught,
        transaction(make_sessionmaker(env.engine)) as session,
    ):
        create_open_study(
            session=session,
            slug="x",
            name="x",
            config={"query_db": str(flat), "attention_checks": 1},
        )
    assert caught.value.field == "attention_checks"


def test_defaults_leave_studies_without_checks() -> None:
    config = StudyConfig()
    assert config.attention_checks == 0 and config.comprehension_check == "off"
    assert config.attention_fail == "screen_out" and config.flags_exclude == "no"
    assert config.flag_same_side_share == 95 and config.flag_hidden_seconds == 30


def test_dry_runs_answer_the_checks(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=3, n_ratings=1, attention_checks=2, comprehension_check="on")
    report = dry_run(env, n=2, seed=1)
    assert sorted({r["iteration"] for r in report.rows}) == [0, 1, 2, 3]
    people = rows(env, ParticipantRow)
    assert [p.phase for p in people] == ["done", "done"]
    shown = rows(env, CheckAnswer)
    attention = [c for c in shown if c.kind == "attention"]
    assert len(attention) == 4 and all(c.passed for c in shown)
    assert not rows(env, Exclusion)
