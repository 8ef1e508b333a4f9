"""The participant page's heartbeat in real Chromium (issue 27, item 3): a page left open on a
query clip keeps its participant "on the page" in the study page's monitoring panel (and
"stuck" once it has made no progress for stuck_minutes), while a participant who makes no
request any more is "idle". Pages beat every second here (RDYN_PAGE_HEARTBEAT_SECONDS=1), so
the test waits for conditions, not for a 20 s period."""

from __future__ import annotations

import os
import sqlite3

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant
from tests.browser.researcher import backdate, log_in, moment, participant_id
from tests.web.helpers import Participant as ApiParticipant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-heartbeat-admin-token"
HEARTBEAT_ENV = "RDYN_PAGE_HEARTBEAT_SECONDS"


@pytest.fixture(scope="module")
def served(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A server of its own whose participant pages beat every second; yields (url, SQLite)."""
    tmp = tmp_path_factory.mktemp("heartbeat-server")
    previous = os.environ.get(HEARTBEAT_ENV)
    os.environ[HEARTBEAT_ENV] = "1"
    try:
        with harness.admin_study_server(tmp, ADMIN_TOKEN) as (url, _query_db):
            yield url, str(tmp / "t.sqlite3")
    finally:
        if previous is None:
            os.environ.pop(HEARTBEAT_ENV, None)
        else:
            os.environ[HEARTBEAT_ENV] = previous


def backdate_last_seen(db: str, pid: str, minutes: float) -> None:
    """As if the participant's last request came ``minutes`` ago."""
    with sqlite3.connect(db) as conn:
        conn.execute("update participants set last_seen_at=? where id=?", (moment(minutes), pid))


def test_a_page_left_open_on_a_clip_is_not_idle(new_page, served, artifacts):  # noqa: ANN001
    url, db = served
    watching = Participant(new_page(), url, "P-watching")
    watching.open()
    watching.to_learning()
    watching.wait_for_choice("subquery")  # query 1.1 on screen; the page now only watches
    # one who left: joined and consented, then no request any more (a closed page's last
    # beat, sent as it hides, could land after the backdating below, so no page here)
    with httpx.Client(base_url=url, timeout=60) as client:
        ApiParticipant(client, "P-closed").ok("consent", {"agree": True})
    watcher, gone = participant_id(db, "P-watching"), participant_id(db, "P-closed")
    for pid in (watcher, gone):
        backdate_last_seen(db, pid, 10)  # their last request was 10 minutes ago
    watching.page.wait_for_function(
        "() => window.RDYN.heartbeat.sent > 0 && window.RDYN.heartbeat.lastStatus === 204"
    )

    admin = new_page(viewport={"width": 1280, "height": 1000})
    errors: list[str] = []
    admin.on("pageerror", lambda e: errors.append(str(e)))
    log_in(admin, url, ADMIN_TOKEN, then=f"/admin/studies/{harness.STUDY}")
    rows = admin.locator("#monitoring table.monitoring-table tbody tr")
    watcher_row = rows.filter(has_text="P-watching")
    closed_row = rows.filter(has_text="P-closed")
    # the heartbeat brings the open page's last-seen time back; the live refresh redraws
    expect(watcher_row).to_have_attribute("data-status", "alive", timeout=30_000)
    expect(watcher_row).to_contain_text("on the page")
    expect(watcher_row).to_contain_text("query 1.1")
    expect(closed_row).to_have_attribute("data-status", "idle")
    expect(closed_row).to_contain_text("idle")
    expect(admin.locator('#monitoring [data-stat="n_idle"]')).to_have_text("1")

    # no progress for 20 minutes on the query while the page is open: stuck (not "idle")
    backdate(db, watcher, 20, last_seen=False)
    expect(watcher_row).to_have_attribute("data-status", "stuck", timeout=30_000)
    expect(watcher_row).to_contain_text("stuck")
    expect(admin.locator('#monitoring [data-stat="n_stuck"]')).to_have_text("1")
    expect(closed_row).to_have_attribute("data-status", "idle")
    assert watching.errors == [] and errors == []
    admin.locator("#monitoring").screenshot(path=artifacts / "admin-monitoring-heartbeat.png")
