"""What a SQLite database file holds, read with the standard library (no SQLAlchemy): the
migration and CLI tests look at files the app wrote."""

from __future__ import annotations

import sqlite3
from pathlib import Path


def tables(path: Path) -> set[str]:
    """The tables of the file, Alembic's bookkeeping table left out."""
    with sqlite3.connect(path) as conn:
        rows = conn.execute("select name from sqlite_master where type = 'table'").fetchall()
    return {name for (name,) in rows} - {"alembic_version"}


def alembic_version(path: Path) -> str | None:
    """The revision the file is at; None when it was never migrated."""
    with sqlite3.connect(path) as conn:
        try:
            row = conn.execute("select version_num from alembic_version").fetchone()
        except sqlite3.OperationalError:
            return None
    return row[0] if row else None
