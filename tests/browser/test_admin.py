"""The researcher dashboard in real Chromium (issue 5): log in, create a study with two
conditions, open it, take one participant through, and inspect them on the dashboard."""

from __future__ import annotations

import os
import shutil

import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-test-admin-token"
SLUG = "pw-admin"


@pytest.fixture(scope="module")
def admin_server(browser, tmp_path_factory):
    """A server of its own with RDYN_ADMIN_TOKEN set; yields (url, query db path)."""
    with harness.admin_study_server(tmp_path_factory.mktemp("admin-server"), ADMIN_TOKEN) as served:
        yield served


def log_in(page, url: str) -> None:
    page.goto(f"{url}/admin")
    expect(page).to_have_url(f"{url}/admin/login?next=%2Fadmin")
    page.get_by_label("Admin token").fill("wrong")
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("alert")).to_have_text("That is not the admin token.")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible()


def create_study(page, query_db: str) -> None:
    page.get_by_role("link", name="New study").first.click()
    page.locator("#f-slug").fill(SLUG)
    page.locator("#f-name").fill("Admin browser study")
    page.get_by_label("Hierarchical queries N").fill("1")
    page.get_by_label("Rating questions").fill("1")
    page.get_by_label("Posterior samples M").fill("202")  # not a multiple of 4: refused
    page.get_by_label("Planner restarts").fill("1")
    page.get_by_label("Query database (.npz path)").fill(query_db)
    page.get_by_label("Condition 1 name").fill("active")
    page.get_by_label("Condition 2 name").fill("random")
    page.get_by_label("Condition 2 acquisition").select_option("random")
    page.get_by_role("button", name="Create study").click()
    error = page.locator(".field.has-error .field-error")
    expect(error).to_contain_text("Must be a multiple of 4")
    expect(page.get_by_label("Condition 2 name")).to_have_value("random")  # values kept
    page.get_by_label("Posterior samples M").fill("200")
    page.get_by_role("button", name="Create study").click()
    expect(page.get_by_role("heading", name="Admin browser study")).to_be_visible()
    expect(page.locator(".panel-head .status")).to_have_text("draft")


def take_part(page, url: str) -> None:
    p = Participant(page, url)
    page.goto(f"{url}/s/{SLUG}?PROLIFIC_PID={p.pid}&STUDY_ID=st1&SESSION_ID=se1")
    p.agree()
    p.read_instructions()
    p.wait_for_choice("practice")
    p.choose("A")
    for label in ("A", "B"):
        p.wait_for_choice("subquery")
        p.choose(label)
    p.rate_all(value=6)
    assert p.completion_code().strip()
    assert p.errors == []
    return p.pid


def test_researcher_runs_a_study_from_the_dashboard(new_page, admin_server, artifacts):
    url, query_db = admin_server
    page = new_page(viewport={"width": 1280, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    log_in(page, url)
    create_study(page, str(query_db))
    page.get_by_role("button", name="Open", exact=True).click()
    expect(page.locator(".panel-head .status")).to_have_text("open")

    pid = take_part(new_page(), url)

    page.reload()
    row = page.locator("table.participants-table[data-group=real] tr", has_text=pid)
    expect(row).to_contain_text("completed")
    expect(page.locator("dl.counts[data-group=real] [data-count=completed]")).to_have_text("1")
    conditions = page.locator("table.condition-table tbody tr")
    expect(conditions).to_have_count(2)
    expect(page.locator("table.condition-table")).to_contain_text("active")
    links = page.locator(".export-links a")
    expect(links).to_have_count(8)
    hrefs = [links.nth(i).get_attribute("href") for i in range(8)]
    assert f"/api/v1/admin/studies/{SLUG}/export/posteriors.json" in hrefs
    page.screenshot(path=artifacts / "admin-dashboard.png", full_page=True)

    row.get_by_role("link").click()
    expect(page.get_by_role("heading", name=f"Participant {pid}")).to_be_visible()
    expect(page.locator("table.answers-table tbody tr")).to_have_count(2)
    clicked = page.locator("table.answers-table tbody td[data-test=clicked]")
    expect(clicked).to_have_text(["A (left)", "B (right)"])  # as the participant clicked
    page.locator("table.answers-table").screenshot(path=artifacts / "admin-answers.png")
    expect(page.locator("#posterior svg.chart").first).to_be_visible()
    expect(page.locator("table.mean-table")).to_contain_text("lane_centre")
    expect(page.locator("table.diagnostics-table tbody tr")).to_have_count(2)  # prior + 1
    expect(page.locator("[data-test=naming-certainty]")).to_contain_text("Naming certainty")
    expect(page.locator("table.evidence-table tbody tr")).to_have_count(3)  # model + 2 others
    expect(page.locator("[data-test=favours-switching]")).to_contain_text("log BF > 2.3")
    expect(page.locator("table.ratings-table tbody tr")).to_have_count(5)
    page.locator("table.answers-table button[data-clip-node]").nth(1).click()
    expect(page.locator("#clip-viewer .clip-player").first).to_have_class(
        harness_re("has-ended"), timeout=20_000
    )
    page.screenshot(path=artifacts / "admin-participant.png", full_page=True)

    page.goto(f"{url}/admin/studies/{SLUG}/analysis")
    expect(page.locator("[data-test=needs]")).to_contain_text("needs ≥ 5")
    expect(page.locator("svg.chart").first).to_be_visible()
    assert errors == []
    if os.environ.get("RDYN_UPDATE_SCREENSHOTS"):
        for name in ("admin-dashboard.png", "admin-participant.png"):
            shutil.copy(artifacts / name, harness.SCREENSHOTS / name)


def harness_re(word: str):
    import re

    return re.compile(rf"\b{word}\b")
