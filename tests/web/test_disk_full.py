"""A full disk under a real ``rdyn serve`` on a SQLite file (issue 32, item 2).

Participants answer; then the disk fills (``RDYN_FAULT_DISK_FULL``: every transaction of the
server sees the file at its current size as the most it may grow, ``app/study/faults.py``):
their writes answer 503 with the storage message and ``Retry-After`` (JSON for the API, the
error page for HTML), nothing half-written stays (``PRAGMA integrity_check`` and the invariants
of every committed transaction, read with ``sqlite3``), and the monitoring page shows it (this
process's count and cause). Then space is back: without a restart the same participants finish,
every acknowledged answer and rating is stored exactly once, every posterior replays bit for
bit, and the 503s the disk could not take are stored as server errors.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from app.web.errors import STORAGE_MESSAGE, STORAGE_RETRY_AFTER_S
from tests.web.conftest import PG_URL_ENV, Server, server_env
from tests.web.helpers import ADMIN, ADMIN_TOKEN, SLUG, admin_login
from tests.web.test_faults import (
    N_QUERIES,
    SUBQUERIES,
    Client,
    check_consistent,
    check_posterior,
    make_config,
    next_action,
    query,
)

# SQLite's own errors on SQLite files: run once, in the SQLite pass (not again in CI's PostgreSQL
# pass of tests/web, where they would test the same thing a second time)
pytestmark = pytest.mark.skipif(
    bool(os.environ.get(PG_URL_ENV)), reason="SQLite storage errors: tested in the SQLite pass"
)
FULL = STORAGE_MESSAGE.format(cause="the disk is full")
MAX_STEPS = 40
MONITORING = f"/api/v1/admin/studies/{SLUG}/monitoring"


@dataclass
class Driven:
    """A participant and what the server acknowledged (200) or refused (503) of theirs."""

    client: Client
    acknowledged: list[tuple[str, dict]] = field(default_factory=list)
    refused: list[httpx.Response] = field(default_factory=list)

    def state(self) -> dict | None:
        """The state (read again while the next step is prepared); None on a 503."""
        for _ in range(MAX_STEPS * 10):
            response = self.client.get()
            if response.status_code == 503:
                self.refused.append(response)
                return None
            assert response.status_code == 200, response.text
            state = response.json()
            if state["step"]["kind"] != "preparing":
                return state
            time.sleep(0.05)
        raise AssertionError("the next step was never ready")

    def drive(self, *, until: Callable[[dict], bool]) -> bool:
        """Take steps until ``until(state)``; False at the first 503 (the disk is full)."""
        state = self.state()
        for _ in range(MAX_STEPS):
            if state is None:
                return False
            if until(state):
                return True
            path, body = next_action(state)
            response = self.client.post(path, body)
            if response.status_code == 503:
                self.refused.append(response)
                return False
            assert response.status_code == 200, response.text
            self.acknowledged.append((path, body))
            state = response.json()
            if state["step"]["kind"] == "preparing":
                state = self.state()
        raise AssertionError(f"not there in {MAX_STEPS} steps: {state}")


def at_query(q: int) -> Callable[[dict], bool]:
    return lambda s: s["step"]["kind"] == "subquery" and s["step"]["query_index"] == q


def done(state: dict) -> bool:
    return state["phase"] == "done"


def check_acknowledged_once(db: Path, driven: Driven) -> None:
    """Every acknowledged answer stored once with its choice; every acknowledged rating too."""
    pid = driven.client.id
    answers = query(
        db,
        "SELECT query_index, subquery, choice FROM shown_subqueries"
        " WHERE participant_id = ? AND choice IS NOT NULL",
        pid,
    )
    stored = {(q, s): c for q, s, c in answers}
    assert len(stored) == len(answers) == N_QUERIES * SUBQUERIES  # the session is complete
    for path, body in driven.acknowledged:
        if path == "answers":
            assert stored[(body["query_index"], body["subquery"])] == body["choice"]
        if path == "ratings":
            rows = query(
                db,
                "SELECT count(*) FROM ratings r JOIN rating_items i ON i.id = r.item_id"
                " WHERE i.participant_id = ? AND i.item_index = ?",
                pid,
                body["item_index"],
            )
            assert rows == [(len(body["ratings"]),)]


def check_refused(response: httpx.Response, *, html: bool = False) -> None:
    assert response.status_code == 503
    assert response.headers["retry-after"] == str(STORAGE_RETRY_AFTER_S)
    if html:
        assert "text/html" in response.headers["content-type"] and FULL in response.text
    else:
        assert response.json() == {"detail": FULL}


def refused_html_clone(admin: httpx.Client) -> httpx.Response:
    """Clone the study from the dashboard's form until the full disk refuses a copy (each copy
    is a study row; one needs a new page sooner or later); that HTML response."""
    page = admin.get(f"/admin/studies/{SLUG}")
    token = re.search(r'name="csrf_token" value="([^"]+)"', page.text).group(1)
    for k in range(200):
        form = {"new_slug": f"copy-{k}", "name": f"Copy {k}", "csrf_token": token}
        response = admin.post(f"/admin/studies/{SLUG}/clone", data=form, follow_redirects=False)
        if response.status_code != 303:
            return response
    raise AssertionError("200 copies of the study fitted on a full disk")


def wait_for(condition: Callable[[], object], what: str, timeout: float = 120.0) -> object:
    deadline = time.monotonic() + timeout
    while not (value := condition()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)
    return value


def test_a_full_disk_answers_503_and_the_participants_finish_once_space_is_back(
    study_db: Callable[..., Path],
    servers: Callable[..., Server],
    tmp_path: Path,
    query_db_path: Path,
) -> None:
    db = study_db("full.sqlite3", n_ratings=1)
    flag = tmp_path / "disk-full"
    env = server_env(f"sqlite:///{db}", learning_workers=1)
    env.update(RDYN_FAULT_DISK_FULL=str(flag), RDYN_ADMIN_TOKEN=ADMIN_TOKEN)
    server = servers(env)
    people = [Driven(Client(server)) for _ in range(3)]
    admin = httpx.Client(base_url=server.url, timeout=120)
    try:
        assert admin_login(admin).status_code == 303
        for person in people:  # each has one posterior update stored
            assert person.drive(until=at_query(1))
        flag.touch()  # the disk is full
        for person in people:  # every update needs new pages: each is refused before the end
            assert not person.drive(until=done)
            for response in person.refused:
                check_refused(response)
        check_refused(refused_html_clone(admin), html=True)
        for person in people:
            check_consistent(db, person.client.id)  # nothing half-written
        refused = sum(len(p.refused) for p in people) + 1
        here = admin.get(MONITORING, headers=ADMIN).json()["errors"]["this_process"]
        assert here["storage_failures"] == refused and here["waiting"] >= 1
        assert here["last_storage_failure"]["cause"] == "the disk is full"
        page = admin.get(f"/admin/studies/{SLUG}").text
        storage = re.search(r'<p data-monitoring="storage"[^>]*>.*?</p>', page).group(0)
        assert " hidden" not in storage and "the disk is full" in storage

        flag.unlink()  # space is back: no restart
        for person in people:
            before = len(person.refused)
            assert person.drive(until=done)
            assert len(person.refused) == before  # nothing refused once space is back

        def stored_errors() -> bool:
            rows = query(db, "SELECT count(*) FROM server_errors WHERE status = 503")
            return rows[0][0] == refused

        wait_for(stored_errors, "the refused requests stored as server errors (heartbeat)")
        here = admin.get(MONITORING, headers=ADMIN).json()["errors"]
        assert here["this_process"]["waiting"] == 0 and here["total"] == refused
    finally:
        admin.close()
        for person in people:
            person.client.close()
    assert query(db, "PRAGMA integrity_check") == [("ok",)]
    for person in people:
        check_consistent(db, person.client.id)
        check_acknowledged_once(db, person)
        check_posterior(db, person.client.id, make_config(query_db_path, 1))
