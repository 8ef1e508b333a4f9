"""The researcher's side of the browser tests: the dashboard login in Chromium, the server's
admin API through the one API client (``app.web.dryrun.client``), and a participant's progress
moved into the past in the server's SQLite file (a stall, without waiting for it)."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
from playwright.sync_api import Page, expect

from app.web.dryrun.client import AdminApi


def log_in(page: Page, url: str, token: str, then: str | None = None) -> None:
    """Log in with the dashboard's form (the admin token as password), then go to ``then``."""
    page.goto(f"{url}/admin/login")
    page.get_by_label("Admin token").fill(token)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible()
    if then is not None:
        page.goto(f"{url}{then}")


def admin_call(url: str, token: str, method: str, path: str, body: dict | None = None) -> dict:
    """Call ``/api/v1/admin{path}`` of the server at ``url``; its JSON answer."""
    with httpx.Client(base_url=url, timeout=60) as client:
        return AdminApi(client, token).call(method, path, body)


def participant_id(db: str | Path, external_id: str) -> str:
    """The id of the participant who joined with ``external_id``."""
    with sqlite3.connect(db) as conn:
        query = "select id from participants where external_id=?"
        ((pid,),) = conn.execute(query, (external_id,)).fetchall()
    return pid


def moment(minutes: float) -> str:
    """``minutes`` ago as the server's SQLite file stores a time (UTC, no zone)."""
    return (datetime.now(UTC) - timedelta(minutes=minutes)).strftime("%Y-%m-%d %H:%M:%S.%f")


def backdate(db: str | Path, pid: str, minutes: float, *, last_seen: bool = True) -> None:
    """Move every sign of the participant's progress ``minutes`` into the past (and their last
    request, unless ``last_seen`` is False)."""
    then = moment(minutes)
    seen = ", last_seen_at=?" if last_seen else ""
    with sqlite3.connect(db) as conn:
        conn.execute(
            f"update participants set created_at=?, consented_at=?, step_started_at=?{seen} "
            "where id=?",
            (then, then, then, *((then,) if last_seen else ()), pid),
        )
        conn.execute("update shown_subqueries set shown_at=? where participant_id=?", (then, pid))
        conn.execute("update practice_answers set created_at=? where participant_id=?", (then, pid))
