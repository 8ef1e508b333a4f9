"""Issue 27 (items 9 and 11, the researcher's side) in real Chromium: the study form's error
summary, a locked form, a draft's actions, the clip viewer and the analysis figures."""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from tests.browser import harness

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-forms-admin-token"


@pytest.fixture(scope="module")
def admin_server(browser, tmp_path_factory):
    """A server of its own with RDYN_ADMIN_TOKEN set; yields (url, query db path)."""
    with harness.admin_study_server(tmp_path_factory.mktemp("forms-server"), ADMIN_TOKEN) as served:
        yield served


def log_in(page, url: str, target: str = "/admin") -> None:
    page.goto(f"{url}/admin/login")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible()
    page.goto(f"{url}{target}")


def test_the_form_shows_every_error_in_a_summary_at_the_top(new_page, admin_server, artifacts):
    url, query_db = admin_server
    page = new_page(viewport=harness.LAPTOP)
    log_in(page, url, "/admin/studies/new")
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
