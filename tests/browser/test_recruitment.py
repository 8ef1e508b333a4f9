"""The recruitment panel and the preview in real Chromium (issue 12): the researcher opens the
study page, copies the Prolific URL, starts a preview and walks it to the first sub-query,
seeing the preview banner and the public title, never the internal name."""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant
from tests.browser.researcher import admin_call, log_in

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-recruitment-admin-token"
INTERNAL = "Internal codename Zebra-7"
TITLE = "Judging cars on a highway"


@pytest.fixture(scope="module")
def admin_server(browser, tmp_path_factory):
    """A server of its own with RDYN_ADMIN_TOKEN set; yields its URL."""
    with harness.admin_study_server(tmp_path_factory.mktemp("recruit-server"), ADMIN_TOKEN) as (
        url,
        _query_db,
    ):
        yield url


def test_the_researcher_copies_the_link_and_previews_the_study(new_page, admin_server, artifacts):
    url = admin_server
    body = {"name": INTERNAL, "config": {"public_title": TITLE}}
    admin_call(url, ADMIN_TOKEN, "PATCH", f"/studies/{harness.STUDY}", body)
    page = new_page(viewport={"width": 1280, "height": 900})
    page.context.grant_permissions(["clipboard-read", "clipboard-write"], origin=url)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    log_in(page, url, ADMIN_TOKEN)
    page.goto(f"{url}/admin/studies/{harness.STUDY}")
    prolific = f"{url}/s/{harness.STUDY}?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}"
    expect(page.locator("#prolific-url")).to_contain_text(prolific)
    expect(page.locator("#recruitment")).to_contain_text(TITLE)
    copy = page.locator("button[data-copy=prolific-url]")
    copy.click()
    expect(copy).to_have_text("Copied")
    expect(page.locator("#copy-status")).to_contain_text("SESSION_ID={{%SESSION_ID%}}")
    pasted = page.evaluate("() => navigator.clipboard.readText()")
    assert pasted == page.locator("#prolific-url").inner_text().strip()
    page.locator("#recruitment").screenshot(path=artifacts / "admin-recruitment.png")

    with page.context.expect_page() as opened:
        page.get_by_role("link", name="Preview").click()
    preview = opened.value
    preview.on("pageerror", lambda e: errors.append(str(e)))
    expect(preview).to_have_url(f"{url}/s/{harness.STUDY}")
    banner = preview.locator("#mode-banner")
    expect(banner).to_contain_text("Preview — nothing you do here is stored as data")
    expect(preview).to_have_title(TITLE)
    expect(preview.locator(".site-name")).to_have_text(TITLE)
    p = Participant(preview, url)
    p.agree()
    p.read_instructions()
    p.wait_for_choice("practice")
    p.choose("A")
    step = p.wait_for_choice("subquery")
    assert step["query_index"] == 0 and step["subquery"] == 1
    expect(banner).to_be_visible()
    assert INTERNAL not in preview.content()
    preview.screenshot(path=artifacts / "preview-subquery.png", full_page=True)
    out = admin_call(url, ADMIN_TOKEN, "GET", f"/studies/{harness.STUDY}")
    assert out["counts"]["real"]["total"] == 0  # the preview counts nowhere
    assert errors == [] and p.errors == []
