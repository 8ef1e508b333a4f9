"""The schema is made by the Alembic migration and matches the models."""

from __future__ import annotations

import sqlite3

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine

from app.study import migrate
from app.study.models import Base


def tables(path) -> set[str]:
    with sqlite3.connect(path) as conn:
        rows = conn.execute("select name from sqlite_master where type = 'table'").fetchall()
    return {name for (name,) in rows} - {"alembic_version"}


def test_upgrade_creates_every_table_and_downgrade_removes_them(tmp_path):
    path = tmp_path / "fresh.sqlite3"
    url = f"sqlite:///{path}"
    migrate.upgrade(url)
    assert tables(path) == set(Base.metadata.tables)
    with sqlite3.connect(path) as conn:
        assert conn.execute("pragma journal_mode").fetchone()[0] == "wal"
    migrate.downgrade(url)
    assert tables(path) == set()
    migrate.upgrade(url)
    assert tables(path) == set(Base.metadata.tables)


def test_the_migrated_schema_matches_the_models(migrated_template):
    engine = create_engine(f"sqlite:///{migrated_template}")
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diff == []
