"""The comprehension check after the instructions, through the participant API."""

from __future__ import annotations

from sqlalchemy import select

from app.study.db import make_sessionmaker
from app.study.models import CheckAnswer, Exclusion
from app.study.models import Participant as ParticipantRow
from app.study.session import checks
from tests.web.helpers import Participant

RIGHT = {q.id: q.correct for q in checks.COMPREHENSION}
WRONG = {**RIGHT, "choose": "fastest"}


def rows(env, model, **where) -> list:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        return list(session.scalars(select(model).filter_by(**where)))


def consented(env, external_id: str) -> Participant:  # noqa: ANN001
    """A participant of ``env`` who consented: at the instructions and their questions."""
    p = Participant(env.client(), external_id)
    p.ok("consent", {"agree": True})
    return p


def attempt(p: Participant, number: int, answers: dict, status: int = 200) -> dict:
    body = {
        "attempt": number,
        "answers": answers,
        "rt_ms": 4000,
        "events": [{"type": "blur", "t_ms": 5}],
    }
    response = p.post("comprehension", body)
    assert response.status_code == status, response.text
    return response.json()


def test_right_answers_lead_to_the_practice(make_env) -> None:  # noqa: ANN001
    env = make_env(comprehension_check="on")
    p = Participant(env.client(), "pid-c")
    step = p.ok("consent", {"agree": True})["step"]
    assert step["kind"] == "instructions"
    comp = step["comprehension"]
    assert (comp["attempt"], comp["attempts"], comp["hints"]) == (0, 2, [])
    assert [q["id"] for q in comp["questions"]] == [q.id for q in checks.COMPREHENSION]
    for shown, q in zip(comp["questions"], checks.COMPREHENSION, strict=True):
        assert sorted(o["id"] for o in shown["options"]) == sorted(dict(q.options))
        assert shown["text"] == q.text and "correct" not in str(shown)
    # the instructions cannot be left without the questions
    response = p.post("advance", {})
    assert response.status_code == 409 and "comprehension" in response.json()["detail"]
    state = attempt(p, 0, RIGHT)
    assert state["phase"] == "practice"
    stored = rows(env, CheckAnswer, participant_id=p.id, kind="comprehension")
    assert [(r.check_index, r.answer, r.passed) for r in stored] == [
        (i, q.correct, True) for i, q in enumerate(checks.COMPREHENSION)
    ]
    assert stored[0].shown["attempt"] == 0 and stored[0].shown["options"]
    assert stored[0].events == [{"type": "blur", "t_ms": 5}] and stored[0].rt_ms == 4000
    assert attempt(p, 0, RIGHT)["phase"] == "practice"  # a resend is applied once
    assert len(rows(env, CheckAnswer, participant_id=p.id)) == 3
    attempt(p, 0, WRONG, status=409)
    assert p.ok("advance", {"choice": "A", "rt_ms": 800})["phase"] == "learning"


def test_a_wrong_answer_shows_the_instructions_again_with_a_hint(make_env) -> None:  # noqa: ANN001
    env = make_env(comprehension_check="on", comprehension_attempts=3)
    p = consented(env, "pid-h")
    state = attempt(p, 0, WRONG)
    assert state["phase"] == "instructions" and state["step"]["text"]
    comp = state["step"]["comprehension"]
    assert comp["attempt"] == 1
    assert comp["hints"] == [next(q.hint for q in checks.COMPREHENSION if q.id == "choose")]
    attempt(p, 0, RIGHT, status=409)  # attempt 0 was answered otherwise
    attempt(p, 2, RIGHT, status=409)  # not the current attempt
    state = attempt(p, 1, RIGHT)
    assert state["phase"] == "practice"
    assert not rows(env, Exclusion)


def test_bad_answers_are_422_and_change_nothing(make_env) -> None:  # noqa: ANN001
    env = make_env(comprehension_check="on")
    p = consented(env, "pid-b")
    before = env.counts()
    attempt(p, 0, {"shown": "continuations"}, status=422)  # not every question
    attempt(p, 0, {**RIGHT, "extra": "x"}, status=422)
    attempt(p, 0, {**RIGHT, "replay": "maybe"}, status=422)
    response = p.post("comprehension", {"attempt": 0, "answers": RIGHT, "rt_ms": -1})
    assert response.status_code == 422
    assert env.counts() == before


def test_running_out_of_attempts_screens_out(make_env) -> None:  # noqa: ANN001
    env = make_env(comprehension_check="on", comprehension_attempts=1, screen_out_code="RET42")
    p = consented(env, "pid-s")
    state = attempt(p, 0, WRONG)
    assert state["phase"] == "screened_out"
    assert state["step"]["code"] == "RET42" and state["step"]["url"] is None
    (exclusion,) = rows(env, Exclusion, participant_id=p.id)
    assert exclusion.rule == "comprehension_check" and "choose" in exclusion.reason
    assert p.post("advance", {}).status_code == 409


def test_flag_rule_goes_on_to_the_practice(make_env) -> None:  # noqa: ANN001
    env = make_env(comprehension_check="on", comprehension_attempts=1, comprehension_fail="flag")
    p = consented(env, "pid-f")
    state = attempt(p, 0, WRONG)
    assert state["phase"] == "practice"
    (row,) = rows(env, ParticipantRow, id=p.id)
    assert [f["flag"] for f in row.flags] == ["comprehension_check"]
    (exclusion,) = rows(env, Exclusion, participant_id=p.id)
    assert exclusion.rule == "comprehension_check"


def test_without_the_check_there_are_no_questions(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "pid-n")
    step = p.ok("consent", {"agree": True})["step"]
    assert "comprehension" not in step
    attempt(p, 0, RIGHT, status=409)
    assert p.ok("advance", {})["phase"] == "practice"


def test_options_are_shuffled_per_participant() -> None:
    orders = {
        tuple(o["id"] for q in checks.comprehension_questions(seed, 0) for o in q["options"])
        for seed in range(12)
    }
    assert len(orders) > 3
    assert checks.comprehension_questions(7, 0) == checks.comprehension_questions(7, 0)
