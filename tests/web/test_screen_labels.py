"""The A/B a participant clicked on screen and the model's tree option are recorded and shown
apart (issue 27, item 6): the left car is always labelled A on screen, and ``left`` says which
tree option (A = node 2p+1) was drawn there, so the two differ whenever ``left`` is B."""

from __future__ import annotations

import csv
import io

from sqlalchemy import select, update

from app.study.db import make_sessionmaker
from app.study.models import CheckAnswer, Exclusion, ShownSubquery
from app.study.session.flow import screen_label
from tests.web.helpers import ADMIN, SLUG, Participant, logged_in


def set_left(env, model, participant_id: str, left: str) -> None:  # noqa: ANN001
    """Draw the participant's pending sub-query (or shown check) with tree option ``left`` on
    the left, as the random side could have."""
    with make_sessionmaker(env.engine)() as session:
        if model is ShownSubquery:
            session.execute(
                update(ShownSubquery)
                .where(
                    ShownSubquery.participant_id == participant_id,
                    ShownSubquery.choice.is_(None),
                )
                .values(left=left)
            )
        else:
            (row,) = session.scalars(
                select(CheckAnswer).where(CheckAnswer.participant_id == participant_id)
            )
            row.shown = {**row.shown, "left": left}
        session.commit()


def click(p: Participant, label: str) -> dict:
    """Click ``label`` ("A" = the left card) on the current sub-query, as the page posts it."""
    step = p.state()["step"]
    assert step["kind"] == "subquery", step
    option = step["left"] if label == "A" else ("B" if step["left"] == "A" else "A")
    body = {
        "query_index": step["query_index"],
        "subquery": step["subquery"],
        "choice": option,
        "rt_ms": 1500,
        "replays": 0,
    }
    return p.ok("answers", body)


def test_the_screen_label_is_the_side_drawn() -> None:
    assert [screen_label(o, "A") for o in "AB"] == ["A", "B"]
    assert [screen_label(o, "B") for o in "AB"] == ["B", "A"]


def test_exports_and_the_participant_page_show_the_label_clicked_and_the_option(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "P-labels")
    p.to_learning()
    set_left(env, ShownSubquery, p.id, "B")  # tree option B on the left, labelled A
    click(p, "A")
    set_left(env, ShownSubquery, p.id, "A")
    click(p, "A")
    response = env.client().get(
        f"/api/v1/admin/studies/{SLUG}/export/subqueries.csv", headers=ADMIN
    )
    assert response.status_code == 200, response.text
    rows = [r for r in csv.DictReader(io.StringIO(response.text)) if r["choice"]]
    assert [(r["left"], r["choice"], r["choice_on_screen"]) for r in rows] == [
        ("B", "B", "A"),
        ("A", "A", "A"),
    ]
    detail = logged_in(env).get(f"/admin/participants/{p.id}.json").json()
    answered = [a for a in detail["answers"] if a["choice"]]
    assert [(a["choice"], a["choice_on_screen"], a["side_chosen"]) for a in answered] == [
        ("B", "A", "left"),
        ("A", "A", "left"),
    ]
    page = logged_in(env).get(f"/admin/participants/{p.id}")
    assert page.status_code == 200
    assert 'data-choice="B" data-choice-on-screen="A"' in page.text
    assert "Clicked on screen" in page.text and "Option (model)" in page.text


def test_a_failed_check_says_what_was_clicked_on_screen(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1)
    p = Participant(env.client(), "P-check")
    p.to_learning()
    p.answer_current("A")
    p.answer_current("A")
    assert p.state()["step"]["kind"] == "check"
    set_left(env, CheckAnswer, p.id, "B")  # the check drawn with tree option B on the left
    step = p.state()["step"]
    assert step["left"] == "B"
    with make_sessionmaker(env.engine)() as session:
        expected = session.scalars(
            select(CheckAnswer.expected).where(CheckAnswer.participant_id == p.id)
        ).one()
    wrong = "B" if expected == "A" else "A"
    body = {"check_index": step["check_index"], "choice": wrong, "rt_ms": 900}
    p.ok("checks", body)
    with make_sessionmaker(env.engine)() as session:
        (exclusion,) = session.scalars(select(Exclusion).where(Exclusion.participant_id == p.id))
    clicked, right = screen_label(wrong, "B"), screen_label(expected, "B")
    assert clicked != wrong  # the on-screen label is not the tree option here
    assert f"clicked {clicked} on screen" in exclusion.reason
    assert f"is {right} on screen" in exclusion.reason
    detail = logged_in(env).get(f"/admin/participants/{p.id}.json").json()
    (check,) = detail["checks"]
    assert (check["answer"], check["answer_on_screen"]) == (wrong, clicked)
    assert (check["expected"], check["expected_on_screen"]) == (expected, right)
    assert check["correct"] is False
