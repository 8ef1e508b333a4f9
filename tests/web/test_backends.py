"""One contract over both database backends: migrations, engine set-up, the participant lock.

PostgreSQL runs when ``RDYN_TEST_DATABASE_URL`` names a server (``scripts/pg_test_server.sh``);
without it those cases are skipped, except under ``CI=true``, where they must run.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import func, inspect, select, text

from app.study import migrate
from app.study.db import make_engine, make_sessionmaker, participant_lock, participant_lock_key
from app.study.models import Base
from tests.web.conftest import PG_SERVER_ENV, PgDatabases, skip_without_postgresql

BACKENDS = ["sqlite", "postgresql"]


@pytest.fixture(scope="module")
def pg_server(pg_databases: PgDatabases | None) -> Iterator[PgDatabases | None]:
    """The server of RDYN_TEST_DATABASE_URL, else of RDYN_TEST_PG_URL, else None."""
    url = os.environ.get(PG_SERVER_ENV)
    if pg_databases is not None or not url:
        yield pg_databases
        return
    databases = PgDatabases(url)
    yield databases
    databases.close()


def require_postgresql(pg_server: PgDatabases | None) -> PgDatabases:
    """The test server, or skip (fail under CI=true) with the reason."""
    if pg_server is not None:
        return pg_server
    skip_without_postgresql()


@pytest.fixture(params=BACKENDS)
def empty_url(
    request: pytest.FixtureRequest, tmp_path: Path, pg_server: PgDatabases | None
) -> Iterator[str]:
    """The URL of an empty, unmigrated database on each backend."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'empty.sqlite3'}"
        return
    databases = require_postgresql(pg_server)
    url = databases.create(migrated=False)
    yield url
    databases.drop(url)


def table_names(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def schema_diff(url: str) -> list:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return compare_metadata(MigrationContext.configure(conn), Base.metadata)
    finally:
        engine.dispose()


def test_migrations_upgrade_and_downgrade_cleanly(empty_url: str) -> None:
    assert table_names(empty_url) == set()
    migrate.upgrade(empty_url)
    assert table_names(empty_url) == set(Base.metadata.tables)
    assert schema_diff(empty_url) == []
    migrate.downgrade(empty_url, "0001")
    migrate.upgrade(empty_url)
    assert schema_diff(empty_url) == []
    migrate.downgrade(empty_url)
    assert table_names(empty_url) == set()
    migrate.upgrade(empty_url)
    assert schema_diff(empty_url) == []


def test_sqlite_only_settings_apply_only_to_sqlite(empty_url: str) -> None:
    engine = make_engine(empty_url)
    try:
        with make_sessionmaker(engine)() as session, session.begin():
            if engine.dialect.name == "sqlite":
                assert session.scalar(text("PRAGMA journal_mode")) == "wal"
                assert session.scalar(text("PRAGMA foreign_keys")) == 1
            else:
                assert engine.pool._pre_ping
                level = session.scalar(text("SHOW transaction_isolation"))
                assert level == "read committed"
            assert session.scalar(text("SELECT 1")) == 1
    finally:
        engine.dispose()


def try_lock(url: str, key: int) -> bool:
    """Whether another connection (as another worker would) can take the advisory lock now."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            taken = bool(conn.scalar(select(func.pg_try_advisory_lock(key))))
            if taken:
                conn.scalar(select(func.pg_advisory_unlock(key)))
            return taken
    finally:
        engine.dispose()


def test_the_participant_lock_excludes_other_connections_on_postgresql(
    pg_server: PgDatabases | None,
) -> None:
    databases = require_postgresql(pg_server)
    url = databases.create(migrated=False)
    engine = make_engine(url)
    try:
        key, other = participant_lock_key("p-1"), participant_lock_key("p-2")
        assert key != other
        with make_sessionmaker(engine)() as session:
            with participant_lock(session, "p-1"):
                session.execute(text("SELECT 1"))
                session.commit()  # the action's commit does not release the lock
                assert not try_lock(url, key)
                assert try_lock(url, other)  # other participants never wait
            assert try_lock(url, key)
            with pytest.raises(RuntimeError), participant_lock(session, "p-1"):
                raise RuntimeError("the action failed")
            assert try_lock(url, key)  # released on error too
    finally:
        engine.dispose()
        databases.drop(url)


def test_the_participant_lock_is_a_no_op_on_sqlite(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'x.sqlite3'}")
    try:
        with make_sessionmaker(engine)() as session, participant_lock(session, "p-1"):
            assert session.scalar(text("SELECT 1")) == 1
    finally:
        engine.dispose()
