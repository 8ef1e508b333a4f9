"""The recruitment panel and the preview in real Chromium (issue 12): the researcher opens the
study page, copies the Prolific URL, starts a preview and walks it to the first sub-query,
seeing the preview banner and the public title, never the internal name."""

from __future__ import annotations

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-recruitment-admin-token"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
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


def log_in(page, url: str) -> None:
    page.goto(f"{url}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible()


def test_the_researcher_copies_the_link_and_previews_the_study(new_page, admin_server, artifacts):
    url = admin_server
    study = f"{url}/api/v1/studies/{harness.STUDY}"
    body = {"name": INTERNAL, "config": {"public_title": TITLE}}
    assert httpx.patch(study, json=body, headers=ADMIN, timeout=60).status_code == 200
    page = new_page(viewport={"width": 1280, "height": 900})
    page.context.grant_permissions(["clipboard-read", "clipboard-write"], origin=url)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    log_in(page, url)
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
    out = httpx.get(f"{url}/api/v1/admin/studies/{harness.STUDY}", headers=ADMIN, timeout=60)
    assert out.json()["counts"]["real"]["total"] == 0  # the preview counts nowhere
    assert errors == [] and p.errors == []
