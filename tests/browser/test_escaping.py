"""Hostile text in real Chromium (issue 6): a consent text, study name and Prolific id made of
markup are shown literally, and no script runs (the JS renders with textContent; the CSP
forbids inline script anyway)."""

from __future__ import annotations

import os
from urllib.parse import quote

import pytest
from playwright.sync_api import expect

from app.web.auth import ensure_admin_token
from app.web.settings import Settings
from tests.browser import harness, researcher

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
MARKUP = ["<script>alert(1)</script>", '"><img src=x onerror=alert(1)>']


def admin_call(base_url: str, method: str, path: str, body: dict | None = None) -> dict:
    """Call the server's admin API with the admin token of this checkout."""
    return researcher.admin_call(
        base_url, ensure_admin_token(Settings.from_env()), method, path, body
    )


@pytest.fixture(scope="module")
def hostile_study(base_url):
    """A study whose name, consent title and consent text are markup."""
    if os.environ.get("RDYN_BROWSER_BASE_URL"):
        pytest.skip("needs the admin token of the server started by the harness")
    query_db = admin_call(base_url, "GET", f"/studies/{harness.STUDY}")["config"]["query_db"]
    text = " ".join(MARKUP)
    config = {"query_db": query_db, "consent_title": text, "consent_text": text, "n_queries": 1}
    admin_call(base_url, "POST", "/studies", {"slug": "xss", "name": text, "config": config})
    admin_call(base_url, "POST", "/studies/xss/open", {})
    return "xss", text


def test_markup_in_the_consent_step_is_shown_literally_and_never_runs(
    new_page, base_url, hostile_study, artifacts
):
    slug, text = hostile_study
    page = new_page()
    dialogs, errors = [], []
    page.on("dialog", lambda dialog: (dialogs.append(dialog.message), dialog.dismiss()))
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{base_url}/s/{slug}?PROLIFIC_PID={quote(MARKUP[1])}&STUDY_ID={quote(MARKUP[0])}")
    expect(page.get_by_role("button", name="I agree")).to_be_visible()
    expect(page.locator("#app")).to_contain_text(text)  # the markup, as text
    assert page.locator("#app img[src=x], #app script").count() == 0
    page.screenshot(path=artifacts / "escaping-consent.png")
    page.get_by_role("button", name="I agree").click()
    expect(page.get_by_role("heading", name="Instructions")).to_be_visible()
    assert dialogs == [] and errors == []
