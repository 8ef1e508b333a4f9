"""The study page's monitoring panel in real Chromium (issue 12, item 5): participants taken
through the API of a real ``rdyn serve``, one stalled for 20 minutes while their page still
polls; the page shows the drop-off funnel and flags the stalled one as stuck, the worker
heartbeats as alive, and its live refresh redraws the funnel when someone new joins."""

from __future__ import annotations

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.researcher import backdate, log_in
from tests.web.helpers import Participant as ApiParticipant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-monitoring-admin-token"
SLUG = harness.STUDY


@pytest.fixture(scope="module")
def served(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A server of its own; yields (url, SQLite file)."""
    tmp = tmp_path_factory.mktemp("monitoring-server")
    with harness.admin_study_server(tmp, ADMIN_TOKEN) as (url, _query_db):
        yield url, tmp / "t.sqlite3"


def test_the_study_page_shows_the_funnel_and_a_stuck_participant(new_page, served, artifacts):  # noqa: ANN001
    url, db = served
    with httpx.Client(base_url=url, timeout=60) as client:
        moving = ApiParticipant(client, "P-moving")
        moving.to_learning()
        stalled = ApiParticipant(client, "P-stalled")
        stalled.to_learning()
        ApiParticipant(client, "P-consent")
        backdate(db, stalled.id, 20)
        stalled.state()  # the stalled participant's page still polls

        page = new_page(viewport={"width": 1280, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        log_in(page, url, ADMIN_TOKEN)
        page.goto(f"{url}/admin/studies/{SLUG}")
        panel = page.locator("#monitoring")
        stuck = panel.locator("table.monitoring-table tr[data-stuck=true]")
        expect(stuck).to_have_count(1)
        expect(stuck).to_contain_text("P-stalled")
        expect(stuck).to_contain_text("stuck")
        expect(panel.locator('[data-stat="n_stuck"]')).to_have_text("1")
        joined = panel.locator('table.funnel-table tr[data-step="joined"] td').nth(1)
        expect(joined).to_have_text("3")
        expect(panel.locator('table.funnel-table tr[data-step="query 1"] td').nth(1)).to_have_text(
            "2"
        )
        expect(panel.locator("table.funnel-table progress").first).to_be_visible()
        expect(panel.locator("table.workers-table tr[data-alive=true]").first).to_be_visible()

        ApiParticipant(client, "P-late")  # the live refresh (every 5 s) redraws the funnel
        expect(joined).to_have_text("4", timeout=20_000)
        expect(panel.locator("table.monitoring-table tr[data-stuck=true]")).to_have_count(1)
        panel.scroll_into_view_if_needed()
        panel.screenshot(path=artifacts / "admin-monitoring.png")
        page.screenshot(path=artifacts / "admin-dashboard-monitoring.png", full_page=True)
    assert errors == []
