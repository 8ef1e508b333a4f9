"""PostgreSQL crashes under a running ``rdyn serve``: an immediate shutdown and a SIGKILL of the
postmaster while participants are mid-session (one holding its advisory lock at the crash).

While the database is down every request (participant, join, admin) answers 503 with
``Retry-After``, never 500; once it is back the same resends succeed on the same server process
(its pools recover, nobody restarts it; after a restart no request saw, the first requests
succeed too: stale pooled connections are replaced), the held lock blocks no one, and at the
end every acknowledged join, answer, rating and admin exclusion is stored exactly once,
everyone finished and every posterior replays bit for bit (``scripts/chaos_checks.py``).

The test crashes a PostgreSQL server of its own (``scripts/pg_test_server.sh start`` with a
private ``RDYN_PG_STATE``), never the shared one of the suite; it runs where the PostgreSQL
tests run (``RDYN_TEST_PG_URL`` or ``RDYN_TEST_DATABASE_URL`` set), else it is skipped.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, func, select
from sqlalchemy.pool import NullPool

from app.study import migrate
from app.study.db import participant_lock_key
from scripts.chaos_checks import Ledger, check_database
from tests.web.conftest import (
    PG_SERVER_ENV,
    PG_URL_ENV,
    Server,
    add_open_study,
    server_env,
    skip_without_postgresql,
)
from tests.web.helpers import ADMIN_TOKEN, SLUG
from tests.web.test_faults import MAX_STEPS, make_config, next_action

ROOT = Path(__file__).resolve().parents[2]
PG_SCRIPT = ROOT / "scripts" / "pg_test_server.sh"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


class PrivatePostgres:
    """A PostgreSQL server of this test alone, crashed and restarted by the script."""

    def __init__(self, state: Path) -> None:
        self.env = {**os.environ, "RDYN_PG_STATE": str(state)}
        self.url = self.run("start")

    def run(self, *args: str) -> str:
        """``scripts/pg_test_server.sh ARGS``; its output."""
        cmd = ["bash", str(PG_SCRIPT), *args]
        done = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, f"{' '.join(args)}: {done.stderr[-2000:]}"
        return done.stdout.strip()


@pytest.fixture
def private_pg(tmp_path: Path) -> Iterator[PrivatePostgres]:
    """A running private PostgreSQL server (stopped and deleted afterwards)."""
    if not (os.environ.get(PG_SERVER_ENV) or os.environ.get(PG_URL_ENV)):
        skip_without_postgresql()
    server = PrivatePostgres(tmp_path / "pg.env")
    try:
        yield server
    finally:
        server.run("stop")


class Walker:
    """A participant sending the fixed choices' actions; acknowledged writes go to ``ledger``."""

    def __init__(self, client: httpx.Client, ledger: Ledger, external: str) -> None:
        self.client, self.ledger, self.external = client, ledger, external
        body = {"external_id": external, "params": {}}
        joined = client.post(f"/api/v1/studies/{SLUG}/participants", json=body)
        assert joined.status_code == 201, joined.text
        self.id = joined.json()["participant_id"]
        self.headers = {"Authorization": f"Bearer {joined.json()['token']}"}
        ledger.joins[external] = self.id
        self.state = self.read()

    def read(self) -> dict:
        r = self.client.get("/api/v1/participant/state", headers=self.headers)
        assert r.status_code == 200, r.text
        return r.json()

    def try_step(self) -> httpx.Response:
        """Send the action of the pending step; on 200 record it and move on."""
        path, body = next_action(self.state)
        r = self.client.post(f"/api/v1/participant/{path}", json=body, headers=self.headers)
        if r.status_code == 200:
            if path == "answers":
                key = (self.id, body["query_index"], body["subquery"])
                self.ledger.answers[key] = body["choice"]
            elif path == "ratings":
                self.ledger.ratings[(self.id, body["item_index"])] = body["ratings"]
            self.state = r.json()
            while self.state["step"]["kind"] == "preparing":
                self.state = self.read()
        return r

    def steps(self, n: int) -> None:
        for _ in range(n):
            r = self.try_step()
            assert r.status_code == 200, r.text

    def finish(self) -> None:
        for _ in range(MAX_STEPS):
            if self.state["phase"] == "done":
                return
            self.steps(1)
        raise AssertionError(f"{self.external} did not finish: {self.state}")


def exclude(client: httpx.Client, pid: str) -> httpx.Response:
    body = {"participant_id": pid, "reason": "restart test"}
    return client.post(f"/api/v1/admin/studies/{SLUG}/exclusions", json=body, headers=ADMIN)


def assert_unavailable(response: httpx.Response) -> None:
    assert response.status_code == 503, response.text
    assert int(response.headers["retry-after"]) > 0


def crash_and_check(
    pg: PrivatePostgres, how: str, client: httpx.Client, walkers: list[Walker], pending: str
) -> None:
    """Crash PostgreSQL (``how``); every request answers 503 with Retry-After; start it again;
    the same requests succeed (``pending``: a participant whose exclusion is then stored)."""
    pg.run("stop-keep", how)
    for walker in walkers:
        assert_unavailable(walker.try_step())
        r = walker.client.get("/api/v1/participant/state", headers=walker.headers)
        assert_unavailable(r)
    join = {"external_id": f"late-{how}", "params": {}}
    assert_unavailable(client.post(f"/api/v1/studies/{SLUG}/participants", json=join))
    assert_unavailable(exclude(client, pending))
    assert_unavailable(client.get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN))
    pg.run("start-again")
    for walker in walkers:  # the page's resend, after the Retry-After
        r = walker.try_step()
        assert r.status_code == 200, r.text


def test_postgresql_crashes_mid_session_lose_nothing_and_need_no_server_restart(
    private_pg: PrivatePostgres, servers: Callable[..., Server], query_db_path: Path
) -> None:
    url = private_pg.run("url")
    migrate.upgrade(url)
    add_open_study(url, name="Restart study", config=make_config(query_db_path, n_ratings=1))
    server = servers(server_env(url, learning_workers=1), grace=30)
    ledger = Ledger()
    client = httpx.Client(base_url=server.url, timeout=60)
    try:
        walkers = [Walker(client, ledger, f"restart-{i}") for i in range(3)]
        for walker, n in zip(walkers, (1, 3, 5), strict=True):  # consent ... sub-query 0/2
            walker.steps(n)
        admin_only = [Walker(client, ledger, f"excluded-{i}") for i in range(2)]

        crash_and_check(private_pg, "--immediate", client, walkers, admin_only[0].id)
        assert exclude(client, admin_only[0].id).status_code == 201
        ledger.exclusions[admin_only[0].id] = "restart test"
        for walker in walkers:
            walker.steps(2)

        # a participant's lock is held by a connection that the crash ends
        holder = create_engine(url, poolclass=NullPool).connect()
        holder.execute(select(func.pg_advisory_lock(participant_lock_key(walkers[0].id))))
        crash_and_check(private_pg, "--kill", client, walkers, admin_only[1].id)
        holder.invalidate()
        assert exclude(client, admin_only[1].id).status_code == 201
        ledger.exclusions[admin_only[1].id] = "restart test"

        # a restart that no request saw: the pooled connections are stale, none fails a request
        private_pg.run("restart", "--immediate")
        for walker in walkers:
            walker.steps(1)

        for walker in [*walkers, *admin_only]:
            walker.finish()
        assert server.process.poll() is None  # the same process served throughout
    finally:
        client.close()
    violations, figures = check_database(url, SLUG, ledger)
    assert violations == []
    assert figures["answers acknowledged"] == figures["answers stored"] == 5 * 6
    assert figures["exclusions stored"] == 2 and figures["advisory locks held after the loop"] == 0
    assert figures["posteriors replayed"] == 5 * 4
