"""Storage that cannot take writes (issue 32, item 2).

At start-up: ``rdyn serve`` (a real subprocess) on a missing or read-only data folder, a
missing, empty or read-only database file, a file that is not a database, or an admin token
file it cannot write says so in one line on stderr and exits 2, no traceback, nothing created.
Running as root (as CI does), file modes stop nothing, so the read-only cases use a read-only
bind mount (skipped where this process may not mount) and the others plain missing paths or a
path under a regular file (they work everywhere).

At run time: ``storage_failure`` names the cause of real SQLite errors (a full file, a
read-only connection) and none for a locked database (that one is "busy").
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import exc as sa_exc
from sqlalchemy import text

from app.study import storage
from app.study.db import make_engine
from tests.browser.harness import ROOT, free_port
from tests.web.conftest import PG_URL_ENV, server_env

# SQLite's own errors on SQLite files: run once, in the SQLite pass (not again in CI's PostgreSQL
# pass of tests/web, where they would test the same thing a second time)
pytestmark = pytest.mark.skipif(
    bool(os.environ.get(PG_URL_ENV)), reason="SQLite storage errors: tested in the SQLite pass"
)
MIGRATE = storage.MIGRATE_FIRST
START_LIMIT_S = 120  # it exits at once; the limit only catches a server that started instead


def serve(database_url: str, **env: str) -> subprocess.CompletedProcess:
    """Run ``rdyn serve`` on ``database_url``; it must exit on its own."""
    environment = {**server_env(database_url, learning_workers=0), **env}
    command = [sys.executable, "-m", "app.cli", "serve", "--port", str(free_port())]
    try:
        return subprocess.run(
            command,
            cwd=ROOT,
            env=environment,
            capture_output=True,
            text=True,
            timeout=START_LIMIT_S,
            check=False,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("rdyn serve started instead of refusing the storage")


def assert_refused(done: subprocess.CompletedProcess, problem: str) -> None:
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [f"rdyn serve: cannot start: {problem}"]
    assert "Traceback" not in done.stdout + done.stderr


@contextlib.contextmanager
def read_only_bind(path: Path) -> Iterator[None]:
    """``path`` (a folder or a file) read-only through a bind mount of itself, or skip."""
    done = subprocess.run(
        ["mount", "--bind", "-o", "ro", str(path), str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"this process may not mount a read-only bind: {done.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["umount", str(path)], check=True)


def test_a_missing_data_folder_is_one_line_and_creates_nothing(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    for folder in (tmp_path / "gone" / "data", tmp_path / "a-file" / "data"):
        done = serve(f"sqlite:///{folder / 'rdyn.sqlite3'}")
        problem = f"the data folder {folder} does not exist (nor the database in it): {MIGRATE}"
        assert_refused(done, problem)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_a_missing_or_empty_database_file_is_one_line(tmp_path: Path) -> None:
    db = tmp_path / "rdyn.sqlite3"
    assert_refused(serve(f"sqlite:///{db}"), f"the database file {db} does not exist: {MIGRATE}")
    assert list(tmp_path.iterdir()) == []
    db.write_bytes(b"")  # a database with no tables
    assert_refused(serve(f"sqlite:///{db}"), f"the database file {db} has no tables: {MIGRATE}")


def test_a_read_only_data_folder_is_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "data"
    folder.mkdir()
    with read_only_bind(folder):
        done = serve(f"sqlite:///{folder / 'rdyn.sqlite3'}")
    assert_refused(done, f"the data folder {folder} is not writable: Read-only file system")
    assert list(folder.iterdir()) == []  # nothing was created


def test_a_read_only_database_file_is_one_line(tmp_path: Path, migrated_template: Path) -> None:
    db = tmp_path / "rdyn.sqlite3"
    db.write_bytes(migrated_template.read_bytes())
    with read_only_bind(db):
        done = serve(f"sqlite:///{db}")
    assert_refused(done, f"the database file {db} is not writable: Read-only file system")
    assert db.read_bytes() == migrated_template.read_bytes()


def test_a_file_that_is_not_a_database_is_one_line(tmp_path: Path) -> None:
    db = tmp_path / "rdyn.sqlite3"
    db.write_text("not a database\n" * 100)
    done = serve(f"sqlite:///{db}")
    assert_refused(done, f"the database file {db} cannot be used: file is not a database")


def test_an_admin_token_file_that_cannot_be_written_is_one_line(
    tmp_path: Path, migrated_template: Path
) -> None:
    db = tmp_path / "rdyn.sqlite3"
    db.write_bytes(migrated_template.read_bytes())
    (tmp_path / "a-file").write_text("")
    token_file = tmp_path / "a-file" / "admin_token"
    done = serve(f"sqlite:///{db}", RDYN_ADMIN_TOKEN="", RDYN_ADMIN_TOKEN_FILE=str(token_file))
    problem = f"cannot write the admin token file {token_file}: File exists ({token_file.parent})"
    assert_refused(done, problem)


def test_a_migrated_database_is_fine(tmp_path: Path, migrated_template: Path) -> None:
    db = tmp_path / "rdyn.sqlite3"
    db.write_bytes(migrated_template.read_bytes())
    assert storage.startup_problem(f"sqlite:///{db}") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rdyn.sqlite3"]  # no probe left
    assert storage.startup_problem("postgresql+psycopg://u@127.0.0.1:1/x") is None


# --- run time: the cause of a failed write ----------------------------------------------------


def test_the_cause_of_real_sqlite_errors(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'x.sqlite3'}")
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE TABLE t (v BLOB)"))
        with engine.connect() as conn:
            conn.exec_driver_sql("PRAGMA max_page_count=1")  # no page more: a full disk
            conn.commit()
            with pytest.raises(sa_exc.OperationalError) as full:
                conn.execute(text("INSERT INTO t VALUES (zeroblob(100000))"))
                conn.commit()
            conn.rollback()
            conn.exec_driver_sql("PRAGMA query_only=1")  # every write refused: read-only
            conn.commit()
            with pytest.raises(sa_exc.OperationalError) as read_only:
                conn.execute(text("INSERT INTO t VALUES (1)"))
                conn.commit()
            conn.rollback()
        holder = sqlite3.connect(tmp_path / "x.sqlite3", timeout=0, isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
        try:
            locked = sqlite3.connect(tmp_path / "x.sqlite3", timeout=0)
            with pytest.raises(sqlite3.OperationalError) as busy:
                locked.execute("INSERT INTO t VALUES (1)")
            locked.close()
        finally:
            holder.execute("ROLLBACK")
            holder.close()
    finally:
        engine.dispose()
    assert storage.storage_failure(full.value) == "the disk is full"
    assert storage.storage_failure(read_only.value) == "the database is read-only"
    assert storage.storage_failure(busy.value) is None  # locked: busy, not storage
    assert storage.storage_failure(ValueError("x")) is None
