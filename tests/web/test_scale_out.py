"""Stateless scale-out: two ``rdyn serve`` processes on different ports share one PostgreSQL
and nothing else. One participant's requests go alternately to both; their session (sub-queries,
sides, selections, posteriors, rating items, ratings) equals that of a twin with the same seed
and the same choices served by one server alone, and no rating item is stored twice.

Needs a PostgreSQL server (``RDYN_TEST_PG_URL`` or ``RDYN_TEST_DATABASE_URL``, e.g. from
``scripts/pg_test_server.sh start``); skipped without one, except under ``CI=true``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import text

from app.study.db import make_engine
from app.web.dryrun.client import ParticipantApi
from tests.web.conftest import (
    PG_SERVER_ENV,
    PG_URL_ENV,
    PgDatabases,
    Server,
    add_open_study,
    server_env,
    skip_without_postgresql,
)
from tests.web.helpers import SLUG
from tests.web.test_faults import MAX_STEPS, make_config, next_action

N_RATINGS = 2


@pytest.fixture
def pg_url(query_db_path: Path) -> Iterator[str]:
    """A fresh migrated PostgreSQL database with the study ``test``; skip without a server."""
    url = os.environ.get(PG_URL_ENV) or os.environ.get(PG_SERVER_ENV)
    if not url:
        skip_without_postgresql()
    databases = PgDatabases(url)
    database = databases.create(migrated=True)
    config = make_config(query_db_path, n_ratings=N_RATINGS)
    add_open_study(database, name="Scale-out study", config=config)
    try:
        yield database
    finally:
        databases.drop(database)
        databases.close()


@pytest.fixture
def serve_pg(servers: Callable[..., Server]) -> Callable[[str], Server]:
    """``serve_pg(url)`` starts an ``rdyn serve`` on a free port on that database."""

    def start(url: str) -> Server:
        env = server_env(url, learning_workers=1)
        env.pop("RDYN_BACKGROUND_PLANNING", None)  # the default: nothing outside a request
        return servers(env, grace=60)

    return start


class Servers:
    """An httpx-style client whose every request goes to the next of ``servers`` in turn."""

    def __init__(self, servers: list[Server]) -> None:
        self.clients = [httpx.Client(base_url=s.url, timeout=120) for s in servers]
        self.sent = 0

    def request(self, method: str, url: str, **options: object) -> httpx.Response:
        client = self.clients[self.sent % len(self.clients)]
        self.sent += 1
        return client.request(method, url, **options)

    def get(self, url: str, **options: object) -> httpx.Response:
        return self.request("GET", url, **options)

    def post(self, url: str, **options: object) -> httpx.Response:
        return self.request("POST", url, **options)

    def close(self) -> None:
        for client in self.clients:
            client.close()


class RoundRobin(ParticipantApi):
    """A participant whose every request goes to the next server in turn."""

    def __init__(self, servers: list[Server]) -> None:
        super().__init__(Servers(servers), SLUG)

    @property
    def sent(self) -> int:
        """The requests sent so far, to all servers."""
        return self.client.sent

    def drive(self) -> list[str]:
        """Answer with the fixed choices until done; the step kinds seen after each action."""
        state, kinds = self.state(), []
        for _ in range(MAX_STEPS):
            if state["phase"] == "done":
                return kinds
            state = self.act(*next_action(state))
            kinds.append(state["step"]["kind"])
        raise AssertionError(f"the participant did not finish in {MAX_STEPS} steps: {state}")

    def close(self) -> None:
        self.client.close()


def copy_seed(url: str, source: str, twin: str) -> None:
    """Give ``twin`` the seed of ``source`` (before either's first draw)."""
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            seed = conn.execute(
                text("SELECT seed FROM participants WHERE id = :p"), {"p": source}
            ).scalar_one()
            conn.execute(
                text("UPDATE participants SET seed = :s WHERE id = :p"), {"s": seed, "p": twin}
            )
    finally:
        engine.dispose()


def session_of(url: str, pid: str) -> dict:
    """What a participant saw and stored, minus times and ids: comparable across participants."""
    queries = {
        "subqueries": "SELECT query_index, subquery, db_query, context_node, node_a, node_b,"
        ' "left", choice FROM shown_subqueries WHERE participant_id = :p'
        " ORDER BY query_index, subquery",
        "selections": "SELECT query_index, db_query, rank FROM query_selections"
        " WHERE participant_id = :p ORDER BY query_index",
        "snapshots": "SELECT iteration, samples, weights, state_arrays FROM posterior_snapshots"
        " WHERE participant_id = :p ORDER BY iteration",
        "rating_items": "SELECT item_index, db_query, CAST(clips AS TEXT),"
        " CAST(variants AS TEXT) FROM rating_items WHERE participant_id = :p ORDER BY item_index",
        "ratings": "SELECT i.item_index, r.clip_id, r.variant, r.value FROM ratings r"
        " JOIN rating_items i ON i.id = r.item_id WHERE i.participant_id = :p"
        " ORDER BY i.item_index, r.clip_id",
    }
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return {
                name: [tuple(row) for row in conn.execute(text(sql), {"p": pid})]
                for name, sql in queries.items()
            }
    finally:
        engine.dispose()


def test_two_servers_on_one_postgresql_serve_one_participant_as_one_server_does(
    pg_url: str, serve_pg: Callable[[str], Server]
) -> None:
    first, second = serve_pg(pg_url), serve_pg(pg_url)
    p = RoundRobin([first, second])
    twin = RoundRobin([first])
    try:
        copy_seed(pg_url, p.id, twin.id)
        kinds = p.drive()
        assert "preparing" not in kinds  # every rating item came with the response needing it
        twin.drive()
        mine, theirs = session_of(pg_url, p.id), session_of(pg_url, twin.id)
        assert len(mine["subqueries"]) > 0 and len(mine["rating_items"]) == N_RATINGS
        assert len(mine["ratings"]) == N_RATINGS * 5
        assert mine == theirs
        assert p.sent >= 12  # join, state, consent, ..., 6 answers, 2 ratings: half to each
        assert first.process.poll() is None and second.process.poll() is None
    finally:
        p.close()
        twin.close()
