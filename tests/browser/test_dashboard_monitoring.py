"""The study page's monitoring panel in real Chromium (issue 12, item 5): participants taken
through the API of a real ``rdyn serve``, one stalled for 20 minutes while their page still
polls; the page shows the drop-off funnel and flags the stalled one as stuck, the worker
heartbeats as alive, and its live refresh redraws the funnel when someone new joins."""

from __future__ import annotations

import sqlite3
import time
from datetime import UTC, datetime, timedelta

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser import harness

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-monitoring-admin-token"
SLUG = harness.STUDY
API = "/api/v1"


@pytest.fixture(scope="module")
def served(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A server of its own; yields (url, SQLite file)."""
    tmp = tmp_path_factory.mktemp("monitoring-server")
    with harness.admin_study_server(tmp, ADMIN_TOKEN) as (url, _query_db):
        yield url, tmp / "t.sqlite3"


class ApiParticipant:
    """A participant driving the participant API of the real server."""

    def __init__(self, client: httpx.Client, external_id: str) -> None:
        self.client = client
        joined = client.post(
            f"{API}/studies/{SLUG}/participants", json={"external_id": external_id, "params": {}}
        )
        assert joined.status_code in (200, 201), joined.text
        self.id = joined.json()["participant_id"]
        self.headers = {"Authorization": f"Bearer {joined.json()['token']}"}

    def post(self, path: str, body: dict) -> dict:
        response = self.client.post(f"{API}/participant/{path}", json=body, headers=self.headers)
        assert response.status_code == 200, response.text
        return response.json()

    def state(self) -> dict:
        deadline = time.monotonic() + 60
        while True:
            response = self.client.get(f"{API}/participant/state", headers=self.headers)
            assert response.status_code == 200, response.text
            if response.json()["step"]["kind"] != "preparing":
                return response.json()
            assert time.monotonic() < deadline
            time.sleep(0.05)

    def to_learning(self) -> None:
        self.post("consent", {"agree": True})
        self.post("advance", {})
        self.post("advance", {"choice": "A", "rt_ms": 900})


def backdate(db: str, pid: str, minutes: int) -> None:
    """Move the participant's progress ``minutes`` into the past (the stall)."""
    then = (datetime.now(UTC) - timedelta(minutes=minutes)).strftime("%Y-%m-%d %H:%M:%S.%f")
    with sqlite3.connect(db) as conn:
        conn.execute(
            "update participants set created_at=?, consented_at=?, last_seen_at=?, "
            "step_started_at=? where id=?",
            (then, then, then, then, pid),
        )
        conn.execute("update shown_subqueries set shown_at=? where participant_id=?", (then, pid))
        conn.execute("update practice_answers set created_at=? where participant_id=?", (then, pid))


def log_in(page, url: str) -> None:  # noqa: ANN001
    page.goto(f"{url}/admin/login")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible()


def test_the_study_page_shows_the_funnel_and_a_stuck_participant(new_page, served, artifacts):  # noqa: ANN001
    url, db = served
    with httpx.Client(base_url=url, timeout=60) as client:
        moving = ApiParticipant(client, "P-moving")
        moving.to_learning()
        stalled = ApiParticipant(client, "P-stalled")
        stalled.to_learning()
        ApiParticipant(client, "P-consent")
        backdate(str(db), stalled.id, 20)
        stalled.state()  # the stalled participant's page still polls

        page = new_page(viewport={"width": 1280, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        log_in(page, url)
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
