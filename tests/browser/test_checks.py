"""Data-quality checks in real Chromium against the real server (issue 12, item 4): a
participant fails an attention check and sees the screen-out page with the code; another
passes the comprehension check (after one wrong attempt and the hint); a trial's events hold
the blur / visibility changes triggered during it and each clip's watch time."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import expect

from app.study.session import checks
from tests.browser import harness
from tests.browser.participant import Participant
from tests.browser.researcher import log_in

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
PROLIFIC_URL = "https://app.prolific.com/submissions/complete?cc={code}"
STUDIES = {
    "checks": {
        "n_queries": 2,
        "n_ratings": 0,
        "samples": 200,
        "attention_checks": 1,
        "screen_out_code": "SCRN42",
        "screen_out_url": PROLIFIC_URL,
    },
    "comp": {"n_queries": 1, "n_ratings": 0, "samples": 200, "comprehension_check": "on"},
}
ADMIN_TOKEN = "browser-checks-admin-token"
RIGHT = {q.id: q.correct for q in checks.COMPREHENSION}
WRONG = {**RIGHT, "replay": "no"}


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory) -> Iterator[tuple[str, Path]]:  # noqa: ANN001
    """A server with the studies of STUDIES and RDYN_ADMIN_TOKEN; (url, its SQLite file)."""
    tmp = tmp_path_factory.mktemp("checks-server")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RDYN_ADMIN_TOKEN", ADMIN_TOKEN)
        with harness.study_server(tmp, studies=STUDIES) as url:
            yield url, tmp / "t.sqlite3"


def query(db: Path, sql: str, *args: object) -> list[tuple]:
    with sqlite3.connect(db) as conn:
        return conn.execute(sql, args).fetchall()


def expected_answer(db: Path, pid: str) -> str:
    rows = query(
        db,
        "SELECT c.expected FROM check_answers c JOIN participants p ON p.id = c.participant_id "
        "WHERE p.external_id = ? AND c.kind = 'attention'",
        pid,
    )
    assert len(rows) == 1, rows
    return rows[0][0]


def test_a_failed_attention_check_shows_the_screen_out_page(new_page, server, artifacts) -> None:  # noqa: ANN001
    url, db = server
    page = new_page()
    p = Participant(page, url, slug="checks")
    p.open()
    p.to_learning()
    p.choose("A")
    p.choose("B")
    step = p.wait_for_choice("check")
    assert step["kind"] == "check"
    expect(page.get_by_role("heading", name=checks.ROAD_QUESTION)).to_be_visible()
    expect(page.locator(".study-progress-text")).to_have_text("Check question")
    page.screenshot(path=artifacts / "attention-check.png", full_page=True)
    wrong = "B" if expected_answer(db, p.pid) == "A" else "A"
    p.choose_option(wrong)
    assert p.screen_out_code() == "SCRN42"
    link = page.get_by_role("link", name="Submit the code on Prolific")
    expect(link).to_have_attribute("href", PROLIFIC_URL.format(code="SCRN42"))
    # one instruction: a code is submitted on Prolific, so nothing says "return"
    expect(page.locator("#app")).to_contain_text("Submit the study on Prolific with this")
    expect(page.locator("#app")).not_to_contain_text("return", ignore_case=True)
    expect(page.locator("#app")).not_to_contain_text("checks")  # the internal name
    page.screenshot(path=artifacts / "screened-out.png", full_page=True)
    page.reload()
    assert p.screen_out_code() == "SCRN42"  # a reload shows the same page
    (phase,) = query(db, "SELECT phase FROM participants WHERE external_id = ?", p.pid)
    assert phase == ("screened_out",)
    rules = query(
        db,
        "SELECT e.rule FROM exclusions e JOIN participants p ON p.id = e.participant_id "
        "WHERE p.external_id = ?",
        p.pid,
    )
    assert rules == [("attention_check",)]
    assert not p.errors


def test_a_passed_attention_check_goes_on_with_the_queries(new_page, server) -> None:  # noqa: ANN001
    url, db = server
    p = Participant(new_page(), url, slug="checks")
    p.open()
    p.to_learning()
    p.choose("A")
    p.choose("A")
    p.wait_for_choice("check")
    p.choose_option(expected_answer(db, p.pid))
    step = p.wait_for_choice("subquery")
    assert (step["query_index"], step["subquery"]) == (1, 1)
    (passed,) = query(
        db,
        "SELECT c.passed FROM check_answers c JOIN participants p ON p.id = c.participant_id "
        "WHERE p.external_id = ?",
        p.pid,
    )
    assert passed == (1,)


def blur_and_hide(page) -> None:  # noqa: ANN001
    """Take the focus away (the window minimised: a real blur and focus) and hide the page
    (headless Chromium never hides a tab, so its visibility state is set and the real
    ``visibilitychange`` event dispatched), then come back."""
    cdp = page.context.new_cdp_session(page)
    cdp.send("Emulation.setFocusEmulationEnabled", {"enabled": False})
    window = cdp.send("Browser.getWindowForTarget")["windowId"]
    cdp.send(
        "Browser.setWindowBounds", {"windowId": window, "bounds": {"windowState": "minimized"}}
    )
    page.evaluate(
        """() => {
          for (const [name, value] of [["hidden", true], ["visibilityState", "hidden"]])
            Object.defineProperty(document, name, { value, configurable: true });
          document.dispatchEvent(new Event("visibilitychange"));
        }"""
    )
    page.wait_for_timeout(50)  # a measurable time hidden (the events' t_ms must differ)
    page.evaluate(
        """() => {
          for (const [name, value] of [["hidden", false], ["visibilityState", "visible"]])
            Object.defineProperty(document, name, { value, configurable: true });
          document.dispatchEvent(new Event("visibilitychange"));
        }"""
    )
    cdp.send("Browser.setWindowBounds", {"windowId": window, "bounds": {"windowState": "normal"}})


def test_comprehension_check_then_a_trial_logs_its_events(new_page, server, artifacts) -> None:  # noqa: ANN001
    url, db = server
    p = Participant(new_page(), url, slug="comp")
    page = p.page
    p.open()
    p.agree()
    p.to_comprehension()
    assert page.locator(".comprehension-question").count() == len(checks.COMPREHENSION)
    page.screenshot(path=artifacts / "comprehension.png", full_page=True)
    p.answer_comprehension(WRONG)
    hints = page.locator(".comprehension-hints")
    expect(hints).to_be_visible()
    expect(hints).to_contain_text(next(q.hint for q in checks.COMPREHENSION if q.id == "replay"))
    expect(page.get_by_role("heading", name="Instructions")).to_be_visible()
    page.screenshot(path=artifacts / "comprehension-hint.png", full_page=True)
    p.to_comprehension()
    expect(page.locator("section[data-step-kind=comprehension]")).to_have_attribute(
        "data-attempt", "1"
    )
    p.answer_comprehension(RIGHT)
    p.wait_for_choice("practice")
    p.choose("A")

    p.wait_for_choice("subquery")
    blur_and_hide(page)
    p.choose("A")
    p.wait_for_next_step()
    rows = query(
        db,
        "SELECT s.events FROM shown_subqueries s JOIN participants p ON p.id = s.participant_id "
        "WHERE p.external_id = ? AND s.query_index = 0 AND s.subquery = 1",
        p.pid,
    )
    events = json.loads(rows[0][0])
    types = [e["type"] for e in events]
    for wanted in ("shown", "play", "ended", "unlock", "blur", "focus", "hidden", "visible"):
        assert wanted in types, (wanted, types)
    assert types.index("hidden") < types.index("visible") < types.index("choose")
    watched = {e["clip"]: e for e in events if e["type"] == "watched"}
    assert set(watched) == {"context", "A", "B"}
    assert all(w["ms"] > 0 and w["plays"] >= 1 for w in watched.values())
    assert all(isinstance(e.get("t_ms"), int) for e in events if e["type"] != "watched")
    attempts = query(
        db,
        "SELECT c.check_index, c.passed FROM check_answers c JOIN participants p "
        "ON p.id = c.participant_id WHERE p.external_id = ? ORDER BY c.check_index",
        p.pid,
    )
    n = len(checks.COMPREHENSION)
    assert [passed for _, passed in attempts] == [1] * (n - 1) + [0] + [1] * n
    assert not p.errors


def test_the_dashboard_lists_flags_and_exclusions_and_excludes_by_hand(
    new_page,
    server,
    artifacts,  # noqa: ANN001
) -> None:
    url, db = server
    p = Participant(new_page(), url, slug="checks", pid="pw-flagged")
    p.open()
    p.to_learning()
    p.choose("A")
    p.choose("A")
    p.wait_for_choice("check")
    p.choose_option("B" if expected_answer(db, p.pid) == "A" else "A")
    p.screen_out_code()
    other = Participant(new_page(), url, slug="checks", pid="pw-manual")
    other.open()
    other.agree()
    (manual_id,) = query(db, "SELECT id FROM participants WHERE external_id = 'pw-manual'")[0]

    page = new_page()
    log_in(page, url, ADMIN_TOKEN, then="/admin/studies/checks")
    section = page.locator("#quality")
    expect(section.get_by_role("heading", name="Data quality")).to_be_visible()
    flagged = section.locator(".exclusions-table tr[data-rule=attention_check]")
    expect(flagged.first).to_be_visible()
    expect(section.locator(".exclusions-table")).to_contain_text("pw-flagged")
    expect(section.locator(".checks-table tr[data-check=attention-0]")).to_be_visible()

    section.get_by_label("Participant id").fill(manual_id)
    section.get_by_label("Reason").fill("said they were distracted")
    section.get_by_role("button", name="Exclude").click()
    row = section.locator(f".exclusions-table tr[data-participant='{manual_id}']")
    expect(row).to_contain_text("said they were distracted")
    expect(row).to_contain_text("manual")
    message = section.locator("[data-part=message]")  # the server's word on recruitment
    expect(message).to_contain_text("Excluded pw-manual. They no longer count as completed")
    expect(message).to_contain_text("no place reopens")
    page.screenshot(path=artifacts / "dashboard-quality.png", full_page=True)
    section.get_by_label("Participant id").fill(manual_id)
    section.get_by_label("Reason").fill("twice")
    section.get_by_role("button", name="Exclude").click()
    expect(section.locator("[data-part=message]")).to_contain_text("already excluded")
    row.get_by_role("button", name="Re-include").click()
    expect(row).to_have_count(0)
    assert query(db, "SELECT count(*) FROM exclusions WHERE participant_id = ?", manual_id) == [
        (0,)
    ]
