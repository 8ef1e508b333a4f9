"""Issue 27 (items 9 and 11, the researcher's side) in real Chromium: the study form's error
summary, a locked form, a draft's actions, the clip viewer and the analysis figures."""

from __future__ import annotations

import re
import time

import httpx
import pytest
from playwright.sync_api import expect

from app.web.dryrun.client import ParticipantApi
from tests.browser import harness
from tests.browser.researcher import admin_call, log_in

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-forms-admin-token"


@pytest.fixture(scope="module")
def admin_server(browser, tmp_path_factory):
    """A server of its own with RDYN_ADMIN_TOKEN set; yields (url, query db path)."""
    with harness.admin_study_server(tmp_path_factory.mktemp("forms-server"), ADMIN_TOKEN) as served:
        yield served


def test_the_form_shows_every_error_in_a_summary_at_the_top(new_page, admin_server, artifacts):
    url, query_db = admin_server
    page = new_page(viewport=harness.LAPTOP)
    log_in(page, url, ADMIN_TOKEN, then="/admin/studies/new")
    page.locator("#f-slug").fill("form-errors")
    page.locator("#f-name").fill("Form errors")
    page.get_by_label("Query database (.npz path)").fill(str(query_db))
    page.get_by_label("Hierarchical queries N").fill("0")
    page.get_by_label("Consent text").fill(" ")
    page.get_by_role("button", name="Create study").click()

    summary = page.locator("#error-summary")
    expect(summary).to_be_in_viewport()  # at the top, not below the fold
    expect(summary).to_be_focused()
    expect(summary.get_by_role("heading")).to_have_text("2 problems to correct before saving")
    items = summary.locator("li")
    expect(items).to_have_count(2)
    expect(items.nth(0)).to_have_text("Hierarchical queries N: must be between 1 and 1000")
    expect(items.nth(1)).to_have_text("Consent text: must not be empty")
    first_fieldset = page.locator("form.study-form fieldset").first.bounding_box()
    assert summary.bounding_box()["y"] < first_fieldset["y"]
    beside = page.locator(".field.has-error", has=page.locator("#f-consent_text"))
    expect(beside.locator(".field-error")).to_have_text("Must not be empty")
    page.screenshot(path=artifacts / "admin-form-errors.png")

    summary.get_by_role("link", name="Consent text").click()
    expect(page.locator("#f-consent_text")).to_be_focused()
    expect(page.locator("#f-consent_text")).to_be_in_viewport()


def test_a_draft_offers_only_open_and_an_open_study_pause_and_close(
    new_page, admin_server, artifacts
):
    url, query_db = admin_server
    admin_call(
        url,
        ADMIN_TOKEN,
        "POST",
        "/studies",
        {"slug": "a-draft", "name": "A draft", "config": {"query_db": str(query_db)}},
    )
    page = new_page(viewport=harness.LAPTOP)
    log_in(page, url, ADMIN_TOKEN, then="/admin/studies/a-draft")
    actions = page.locator(".panel-head .button-row")
    expect(actions.get_by_role("button", name="Open", exact=True)).to_be_visible()
    for name in ("Pause", "Close"):
        expect(actions.get_by_role("button", name=name, exact=True)).to_have_count(0)
    page.screenshot(path=artifacts / "admin-draft-actions.png")
    actions.get_by_role("button", name="Open", exact=True).click()
    expect(page.locator(".panel-head .status")).to_have_text("open")
    for name in ("Pause", "Close"):
        expect(actions.get_by_role("button", name=name, exact=True)).to_be_visible()
    expect(actions.get_by_role("button", name="Open", exact=True)).to_have_count(0)


def test_a_locked_form_shows_which_fields_are_locked_and_why(new_page, admin_server, artifacts):
    url, query_db = admin_server
    config = {"query_db": str(query_db), "n_queries": 2, "samples": 200}
    admin_call(
        url, ADMIN_TOKEN, "POST", "/studies", {"slug": "locked", "name": "Locked", "config": config}
    )
    admin_call(url, ADMIN_TOKEN, "POST", "/studies/locked/open")
    with httpx.Client(base_url=url, timeout=60) as client:
        ParticipantApi(client, "locked", "real-1").act("consent", {"agree": True})
    page = new_page(viewport=harness.LAPTOP)
    log_in(page, url, ADMIN_TOKEN, then="/admin/studies/locked/edit")
    modes = page.get_by_label("Modes k")
    expect(modes).to_be_disabled()
    locked = page.locator(".field.field-locked", has=page.locator("#f-modes"))
    expect(locked.locator(".locked-note")).to_have_text(
        "Locked: a participant has started (clone the study to change it)"
    )
    expect(page.get_by_label("Consent text")).to_be_enabled()
    expect(page.locator(".field.field-locked", has=page.locator("#f-consent_text"))).to_have_count(
        0
    )
    colour = modes.evaluate("e => getComputedStyle(e).borderStyle")
    assert colour == "dashed"  # looks different from an editable field, not only disabled
    page.screenshot(path=artifacts / "admin-locked-form.png")
    page.get_by_label("Consent title").fill("A fixed title")
    page.get_by_role("button", name="Save changes").click()
    expect(page.locator(".panel-head h1")).to_have_text("Locked")


def _dry_run(url: str) -> None:
    job = admin_call(url, ADMIN_TOKEN, "POST", f"/studies/{harness.STUDY}/dry-run", {"n": 1})
    deadline = time.monotonic() + 300
    while job["status"] == "running":
        assert time.monotonic() < deadline, "the dry run did not finish"
        time.sleep(0.5)
        job = admin_call(url, ADMIN_TOKEN, "GET", f"/dry-runs/{job['id']}")
    assert job["status"] == "done", job


TITLE_FITS_JS = """() => [...document.querySelectorAll("svg.chart")].map((svg) => {
  const title = svg.querySelector(":scope > text");
  const box = title.getBBox();
  return {title: title.textContent, right: box.x + box.width, width: svg.viewBox.baseVal.width};
})"""


def test_the_analysis_and_the_clip_viewer_of_one_participant(new_page, admin_server, artifacts):
    url, _query_db = admin_server
    _dry_run(url)
    page = new_page(viewport=harness.LAPTOP)
    log_in(page, url, ADMIN_TOKEN, then=f"/admin/studies/{harness.STUDY}/analysis?simulated=true")
    expect(page.locator("[data-test=cohort]")).to_contain_text("1 participant (")
    expect(page.locator("[data-test=cohort]")).not_to_contain_text("1 participants")
    expect(page.locator("svg.chart").first).to_be_visible()
    titles = page.evaluate(TITLE_FITS_JS)
    assert any("Fig. 5b" in t["title"] for t in titles), titles
    for t in titles:  # every figure's title fits in its figure (Fig. 5b's was clipped)
        assert t["right"] <= t["width"], t
    page.screenshot(path=artifacts / "admin-analysis.png", full_page=True)

    dashboard = page.request.get(f"{url}/admin/studies/{harness.STUDY}.json").json()
    (simulated,) = dashboard["simulated"]["participants"]
    page.goto(f"{url}/admin/participants/{simulated['id']}")
    rows = page.locator("table.answers-table tbody tr")
    expect(rows).to_have_count(4)  # N = 2 queries of s = 2 sub-queries
    last = rows.last
    last.get_by_role("button", name="B", exact=True).click()  # far down the page
    viewer = page.locator("#clip-viewer")
    expect(viewer).to_be_in_viewport()
    players = viewer.locator(".clip-player")
    expect(players).to_have_count(2)  # A and B side by side, as the participant saw them
    left, right = players.nth(0).bounding_box(), players.nth(1).bounding_box()
    assert abs(left["y"] - right["y"]) < 1 and left["x"] + left["width"] <= right["x"]
    expect(viewer.locator(".clip-viewer-side")).to_have_text(
        [re.compile(r"^A on screen"), re.compile(r"^B on screen")]
    )
    for i in range(2):
        expect(players.nth(i)).to_have_class(re.compile("has-ended"), timeout=30_000)
    page.screenshot(path=artifacts / "admin-clip-viewer.png")
    last.get_by_role("button", name="context", exact=True).click()
    expect(players).to_have_count(1)
    expect(players.first).to_have_class(re.compile("has-ended"), timeout=30_000)
    viewer.get_by_role("button", name="Close").click()
    expect(viewer).to_be_hidden()
