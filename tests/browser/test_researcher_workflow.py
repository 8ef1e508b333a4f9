"""The whole researcher workflow of an online study in real Chromium against a real server
(issue 12, "done when"): create a study with two conditions and a target of 4 from the
dashboard, preview it, run 2 pilot participants, open it, copy the recruitment URL and take
participants through it — one fails the attention check and is screened out with the
screen-out code, one stalls and is flagged as stuck (then finishes) — see the study turn
newcomers away at 4 completions, exclude one participant, and download the Psych-DS ZIP
whose files agree with the dashboard."""

from __future__ import annotations

import csv
import io
import json
import sqlite3
import zipfile
from pathlib import Path

import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant
from tests.browser.researcher import backdate, log_in, participant_id

pytestmark = pytest.mark.timeout(900)
ADMIN_TOKEN = "browser-workflow-admin-token"
SLUG = "pw-flow"
INTERNAL = "Internal name Heron-3"
TITLE = "How people judge driving on a highway"
SCREEN_OUT = "SCRN77"


@pytest.fixture(scope="module")
def served(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A server of its own; yields (url, query database path, SQLite file)."""
    tmp = tmp_path_factory.mktemp("workflow-server")
    with harness.admin_study_server(tmp, ADMIN_TOKEN) as (url, query_db):
        yield url, query_db, tmp / "t.sqlite3"


def rows(db: Path, sql: str, *args: object) -> list[tuple]:
    with sqlite3.connect(db) as conn:
        return conn.execute(sql, args).fetchall()


def expected_check_answer(db: Path, external_id: str) -> str:
    """The tree option ("A"/"B") a participant's attention check expects (as the server
    stored it when it showed the check)."""
    (row,) = rows(
        db,
        "SELECT c.expected FROM check_answers c JOIN participants p ON p.id = c.participant_id "
        "WHERE p.external_id = ? AND c.kind = 'attention'",
        external_id,
    )
    return row[0]


def create_study(page, query_db: Path) -> None:  # noqa: ANN001
    page.get_by_role("link", name="New study").first.click()
    page.locator("#f-slug").fill(SLUG)
    page.locator("#f-name").fill(INTERNAL)
    page.get_by_label("Hierarchical queries N").fill("2")
    page.get_by_label("Rating questions").fill("1")
    page.get_by_label("Posterior samples M").fill("200")
    page.get_by_label("Planner restarts").fill("1")
    page.get_by_label("Query database (.npz path)").fill(str(query_db))
    page.get_by_label("Condition 1 name").fill("active")
    page.get_by_label("Condition 2 name").fill("random")
    page.get_by_label("Condition 2 acquisition").select_option("random")
    page.get_by_label("Public title").fill(TITLE)
    page.get_by_label("Screen-out code").fill(SCREEN_OUT)
    page.get_by_label("Target sample size").fill("4")
    page.get_by_label("Attention checks").fill("1")
    page.get_by_role("button", name="Create study").click()
    expect(page.get_by_role("heading", name=INTERNAL)).to_be_visible()
    expect(page.locator(".panel-head .status")).to_have_text("draft")


def dashboard(page, url: str) -> dict:  # noqa: ANN001
    """The study page's JSON twin, fetched with the researcher's logged-in session."""
    response = page.request.get(f"{url}/admin/studies/{SLUG}.json")
    assert response.status == 200, response.text()
    return response.json()


def finish(p: Participant, db: Path, *, pass_check: bool = True) -> None:
    """From the first sub-query: query 1, the attention check, query 2, the rating item."""
    p.choose("A")
    p.choose("B")
    p.wait_for_choice("check")
    expected = expected_check_answer(db, p.pid)
    if not pass_check:
        p.choose_option("B" if expected == "A" else "A")
        return
    p.choose_option(expected)
    p.choose("B")
    p.choose("A")
    p.rate_all(value=5)
    assert p.completion_code().strip()


def recruit(page, link: str, pid: str) -> None:  # noqa: ANN001
    """Follow the pasted recruitment link as Prolific fills it in for participant ``pid``."""
    filled = (
        link.replace("{{%PROLIFIC_PID%}}", pid)
        .replace("{{%STUDY_ID%}}", "prolific-study-1")
        .replace("{{%SESSION_ID%}}", f"session-{pid}")
    )
    page.goto(filled)


def test_the_researcher_runs_an_online_study_from_pilot_to_export(new_page, served, artifacts):  # noqa: ANN001
    url, query_db, db = served
    page = new_page(viewport={"width": 1280, "height": 1000})
    page.context.grant_permissions(["clipboard-read", "clipboard-write"], origin=url)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    log_in(page, url, ADMIN_TOKEN)
    create_study(page, query_db)
    study_page = f"{url}/admin/studies/{SLUG}"

    # --- preview: every page with real clips; nothing stored as data ---
    with page.context.expect_page() as opened:
        page.get_by_role("link", name="Preview").click()
    preview = opened.value
    expect(preview.locator("#mode-banner")).to_contain_text("Preview")
    expect(preview).to_have_title(TITLE)
    viewer = Participant(preview, url, slug=SLUG)
    viewer.to_learning()
    assert viewer.wait_for_choice("subquery")["query_index"] == 0
    assert INTERNAL not in preview.content()
    preview.close()
    view = dashboard(page, url)
    assert view["real"]["total"] == 0 and view["pilot"]["total"] == 0

    # --- two pilot participants through the pilot link, while the study is a draft ---
    page.goto(study_page)
    pilot_link = page.locator("#pilot-url").inner_text().strip()
    for k in range(2):
        pilot = Participant(new_page(), url, pid=f"pilot-{k}", slug=SLUG)
        pilot.page.goto(f"{pilot_link}&PROLIFIC_PID={pilot.pid}")
        pilot.to_learning()
        finish(pilot, db)
        assert pilot.errors == []
    view = dashboard(page, url)
    assert view["pilot"]["counts"]["completed"] == 2 and view["real"]["total"] == 0

    # --- open it and copy the recruitment URL ---
    page.goto(study_page)
    page.get_by_role("button", name="Open").click()
    expect(page.locator(".panel-head .status")).to_have_text("open")
    page.locator("button[data-copy=prolific-url]").click()
    link = page.evaluate("() => navigator.clipboard.readText()")
    assert link.startswith(f"{url}/s/{SLUG}?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}")
    assert "STUDY_ID={{%STUDY_ID%}}" in link and "SESSION_ID={{%SESSION_ID%}}" in link

    # --- P1 fails the attention check: screened out with the screen-out code ---
    p1 = Participant(new_page(), url, pid="P1-inattentive", slug=SLUG)
    recruit(p1.page, link, p1.pid)
    expect(p1.page).to_have_title(TITLE)
    p1.to_learning()
    finish(p1, db, pass_check=False)
    assert p1.screen_out_code().strip() == SCREEN_OUT
    expect(p1.page.locator("#app")).to_contain_text("Submit the study on Prolific")
    expect(p1.page.locator("#app")).not_to_contain_text("return", ignore_case=True)

    # --- P2 completes; P3 stalls (flagged stuck while the page polls), then finishes ---
    p2 = Participant(new_page(), url, pid="P2", slug=SLUG)
    recruit(p2.page, link, p2.pid)
    p2.to_learning()
    finish(p2, db)
    p3 = Participant(new_page(), url, pid="P3-stalled", slug=SLUG)
    recruit(p3.page, link, p3.pid)
    p3.to_learning()
    p3.wait_for_choice("subquery")
    backdate(db, participant_id(db, p3.pid), 20)
    p3.page.reload()  # the page asks the server again: polling, with no progress for 20 min
    p3.wait_for_choice("subquery")
    page.goto(study_page)
    stuck = page.locator("#monitoring table.monitoring-table tr[data-stuck=true]")
    expect(stuck).to_have_count(1)
    expect(stuck).to_contain_text(p3.pid)
    page.locator("#monitoring").screenshot(path=artifacts / "workflow-monitoring.png")
    p4 = Participant(new_page(), url, pid="P4", slug=SLUG)
    recruit(p4.page, link, p4.pid)
    p4.to_learning()
    finish(p4, db)
    finish(p3, db)
    p5 = Participant(new_page(), url, pid="P5", slug=SLUG)
    recruit(p5.page, link, p5.pid)
    p5.to_learning()
    finish(p5, db)
    for p in (p1, p2, p3, p4, p5):
        assert p.errors == [], p.errors

    # --- the target of 4 completions is reached: a newcomer is turned away ---
    late = new_page()
    recruit(late, link, "P6-late")
    expect(late.locator("body")).to_contain_text("full")
    assert INTERNAL not in late.content()
    view = dashboard(page, url)
    real = {r["external_id"]: r for r in view["real"]["participants"]}
    assert set(real) == {"P1-inattentive", "P2", "P3-stalled", "P4", "P5"}
    assert view["real"]["counts"]["completed"] == 4
    assert view["real"]["counts"]["screened_out"] == 1
    assert real["P1-inattentive"]["exclusion"]["rule"] == "attention_check"
    assert sorted(c["condition"] for c in view["conditions"]) == ["active", "random"]
    assert sum(c["completed"] for c in view["conditions"]) == 4

    # --- exclude P4 by hand, with a reason, from the dashboard ---
    page.goto(study_page)
    page.locator("#exclude-participant").fill(real["P4"]["id"])
    page.locator("#exclude-reason").fill("reported a technical problem")
    page.get_by_role("button", name="Exclude").click()
    exclusions = page.locator("#quality table.exclusions-table")
    expect(exclusions).to_contain_text("reported a technical problem")
    expect(exclusions).to_contain_text("attention_check")
    # the result says the exclusion reopened a place; completed is finished and not excluded
    message = page.locator("#quality [data-part=message]")
    expect(message).to_contain_text("reopens a recruitment place")
    expect(message).to_contain_text("3 / 4 completed")
    note = page.locator('dl.counts[data-group="real"] [data-count-note="completed_excluded"]')
    expect(note).to_have_text("(1 excluded)", timeout=15_000)  # the next poll of the JSON twin
    expect(page.locator('dl.counts[data-group="real"] [data-count="completed"]')).to_have_text("3")
    target = page.locator("p.target-progress")
    expect(target).to_contain_text("Completions 3 (1 excluded) / 4 target")
    expect(target.locator('[data-target="full"]')).to_be_hidden()  # the place reopened
    p4_condition = real["P4"]["condition"]
    quota_row = page.locator("table.quota-table tr", has_text=p4_condition)
    expect(quota_row.locator("td").nth(1)).to_have_text("1")  # P4's condition: 2 → 1
    page.screenshot(path=artifacts / "workflow-dashboard.png", full_page=True)
    quality = page.request.get(f"{url}/api/v1/admin/studies/{SLUG}/quality").json()
    (check,) = quality["checks"]["attention"]  # the real participants' only: not the pilots'
    assert (check["answered"], check["passed"]) == (5, 4)

    # --- the Psych-DS ZIP agrees with the dashboard ---
    page.goto(study_page)
    with page.expect_download() as download:
        page.get_by_role("link", name="psychds.zip").click()
    archive = zipfile.ZipFile(download.value.path())
    names = set(archive.namelist())
    assert "dataset_description.json" in names
    description = json.loads(archive.read("dataset_description.json"))
    assert description["@type"] == "Dataset" and description["name"]
    summary_name = "data/study-pwflow_summary_data.csv"
    assert summary_name in names, names
    summary = list(csv.DictReader(io.StringIO(archive.read(summary_name).decode("utf-8"))))
    view = dashboard(page, url)
    kept = {
        r["id"] for r in view["real"]["participants"] if not r["excluded"]
    }  # the dashboard's real participants who are not excluded
    assert {r["participant_id"] for r in summary} == kept
    assert {real[x]["id"] for x in ("P2", "P3-stalled", "P5")} == kept
    measured = {v["name"] for v in description["variableMeasured"]}
    assert set(summary[0]) <= measured
    participants_name = "data/study-pwflow_participants_data.csv"
    participants = archive.read(participants_name).decode("utf-8")
    assert real["P4"]["id"] not in participants and "pilot-0" not in participants
    assert errors == []
