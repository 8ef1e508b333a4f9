"""A study offering "About the same" (weak_answers on, issue 29) in real Chromium: the third
button unlocks with the choices, its answer is stored as "S" and the query goes on with the
option drawn from the participant's seed."""

from __future__ import annotations

import sqlite3

import pytest
from playwright.sync_api import expect

from app.study import seeds
from tests.browser import harness
from tests.browser.participant import STEP_TIMEOUT_MS, Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine

SLUG = "weak"
CONFIG = {"weak_answers": "on", "n_queries": 1, "n_ratings": 0, "samples": 200}


@pytest.fixture(scope="module")
def weak_server(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A real `rdyn serve` with the weak-answer study; yields (URL, its SQLite file)."""
    tmp = tmp_path_factory.mktemp("browser-weak")
    with harness.study_server(tmp, studies={SLUG: CONFIG}) as url:
        yield url, tmp / "t.sqlite3"


def stored(database, pid: str) -> tuple[int, list[tuple]]:  # noqa: ANN001
    with sqlite3.connect(database) as db:
        (seed,) = db.execute(
            "SELECT seed FROM participants WHERE external_id = ?", (pid,)
        ).fetchone()
        rows = db.execute(
            "SELECT s.subquery, s.choice, s.node_a, s.node_b, s.context_node FROM "
            "shown_subqueries s JOIN participants p ON s.participant_id = p.id "
            "WHERE p.external_id = ? ORDER BY s.subquery",
            (pid,),
        ).fetchall()
    return seed, rows


def test_about_the_same_is_a_third_button_and_is_stored(weak_server, new_page, artifacts):
    url, database = weak_server
    page = new_page()
    p = Participant(page, url, slug=SLUG)
    p.open()
    p.to_learning()
    p.wait_for_choice("subquery")
    same = page.get_by_role("button", name="About the same")
    expect(same).to_be_enabled(timeout=STEP_TIMEOUT_MS)
    page.screenshot(path=str(artifacts / "weak-answer-subquery.png"))
    p.mark_stale()
    same.click()
    p.wait_for_next_step()
    second = p.wait_for_choice("subquery")
    assert second["subquery"] == 2
    expect(page.get_by_role("button", name="About the same")).to_be_enabled()
    p.choose("A")
    page.wait_for_function("() => document.body.dataset.phase === 'done'", timeout=STEP_TIMEOUT_MS)
    assert not p.errors
    seed, rows = stored(database, p.pid)
    assert [r[1] for r in rows][0] == "S" and rows[1][1] in ("A", "B")
    option = seeds.continued_option(seed, 0, 1, "S")
    assert rows[1][4] == (rows[0][2] if option == "A" else rows[0][3])
