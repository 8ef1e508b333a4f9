"""Online backups of the study database and their restore (``rdyn backup``, ``rdyn restore``).

SQLite: SQLite's online backup API (``sqlite3.Connection.backup``) copies the file in one step,
inside one read transaction, so the copy is the database as one commit left it while the
server goes on writing (WAL: readers never block writers). The copy is written to a temporary
file beside the destination, switched to a single file (journal mode DELETE), checked
(``PRAGMA integrity_check``) and only then renamed into place: a destination is either the
whole backup or absent. PostgreSQL: ``pg_dump --format=custom --compress=1`` inside an
exported snapshot (``pg_export_snapshot``), so the dump and the counts printed with it are the
same moment; ``pg_restore --single-transaction`` into an empty database (all or nothing).

``app.study.backup_check`` checks a backup (integrity, counts, every posterior replayed).
"""

from __future__ import annotations

import glob
import os
import shutil
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from sqlalchemy import Connection, Engine, create_engine, make_url, text
from sqlalchemy.exc import DBAPIError
from sqlalchemy.pool import NullPool

from app.study.db import is_sqlite

SQLITE_MAGIC = b"SQLite format 3\x00"
PG_DUMP_MAGIC = b"PGDMP"  # the first bytes of a pg_dump custom-format archive
# (label, SQL) of what a backup holds, printed after every backup, restore and check
COUNTS = (
    ("studies", "SELECT count(*) FROM studies"),
    ("participants", "SELECT count(*) FROM participants"),
    ("answers", "SELECT count(*) FROM shown_subqueries WHERE choice IS NOT NULL"),
    ("posterior snapshots", "SELECT count(*) FROM posterior_snapshots"),
    ("ratings", "SELECT count(*) FROM ratings"),
)


class BackupError(Exception):
    """A backup or restore that cannot be done; nothing was changed (the message says why)."""


@dataclass
class BackupReport:
    """What a backup or restore wrote: where, how big, how long, and what it holds."""

    path: Path | None  # the backup file (a restore: the database file; None on PostgreSQL)
    size_bytes: int
    seconds: float
    counts: dict[str, int]
    revision: str | None  # the schema's Alembic revision

    def summary(self) -> str:
        """One line: size, time and counts."""
        held = ", ".join(f"{n} {label}" for label, n in self.counts.items())
        return f"{self.size_bytes / 1e6:.1f} MB in {self.seconds:.2f} s: {held}"


def counts(conn: Connection | sqlite3.Connection) -> dict[str, int]:
    """Rows of study data in the database of ``conn`` (``COUNTS``)."""
    if isinstance(conn, sqlite3.Connection):
        return {label: int(conn.execute(sql).fetchone()[0]) for label, sql in COUNTS}
    return {label: int(conn.execute(text(sql)).scalar_one()) for label, sql in COUNTS}


def head_revision() -> str:
    """The newest Alembic revision of this code."""
    from alembic.script import ScriptDirectory

    from app.study import migrate

    return ScriptDirectory.from_config(migrate.alembic_config("sqlite://")).get_current_head()


def sqlite_path(url: str) -> Path:
    """The file of a SQLite ``url``, or BackupError for an in-memory database."""
    database = make_url(url).database
    if database in (None, "", ":memory:"):
        raise BackupError(f"DATABASE_URL {url} is an in-memory database: nothing to back up")
    return Path(database)


def is_sqlite_file(path: Path) -> bool:
    """Whether ``path`` is a file starting with SQLite's header."""
    with path.open("rb") as f:
        return f.read(len(SQLITE_MAGIC)) == SQLITE_MAGIC


def read_only(path: Path) -> sqlite3.Connection:
    """A read-only connection to the SQLite file ``path`` (never creates or changes it)."""
    uri = f"file:{quote(str(path.resolve()))}?mode=ro"
    return sqlite3.connect(uri, uri=True, timeout=30, check_same_thread=False)


def read_only_engine(path: Path) -> Engine:
    """A SQLAlchemy engine on the SQLite file ``path``, read-only."""
    return create_engine("sqlite://", creator=lambda: read_only(path), poolclass=NullPool)


def sqlite_revision(conn: sqlite3.Connection) -> str | None:
    """The Alembic revision stored in a SQLite database (None before any migration)."""
    try:
        row = conn.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.DatabaseError:
        return None
    return row[0] if row else None


def check_sqlite_copy(conn: sqlite3.Connection, what: str) -> dict[str, int]:
    """Integrity and foreign keys of a SQLite copy, or BackupError; its counts."""
    problems = [r[0] for r in conn.execute("PRAGMA integrity_check")]
    if problems != ["ok"]:
        raise BackupError(f"{what} fails PRAGMA integrity_check: {'; '.join(problems[:5])}")
    orphans = conn.execute("PRAGMA foreign_key_check").fetchall()
    if orphans:
        raise BackupError(f"{what} has {len(orphans)} rows without their parent: {orphans[:3]}")
    try:
        return counts(conn)
    except sqlite3.DatabaseError as exc:
        raise BackupError(f"{what} is not a study database: {exc}") from exc


@contextmanager
def staged(dest: Path) -> Iterator[Path]:
    """A temporary file beside ``dest``, removed unless the block renamed it into place."""
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
    with suppress(FileNotFoundError):
        tmp.unlink()
    try:
        yield tmp
    finally:
        with suppress(FileNotFoundError):
            tmp.unlink()


def publish(tmp: Path, dest: Path) -> None:
    """Flush ``tmp`` to disk and rename it to ``dest`` atomically (the folder synced too)."""
    with tmp.open("rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, dest)
    folder = os.open(dest.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def copy_sqlite(source: sqlite3.Connection, tmp: Path, what: str) -> tuple[dict[str, int], str]:
    """Copy ``source`` into the new file ``tmp`` with the backup API in one step (one read
    transaction: a consistent copy), as a single file (journal mode DELETE); check it.
    Its counts and Alembic revision."""
    target = sqlite3.connect(tmp)
    try:
        source.backup(target)  # pages=-1: every page in one step, under one read lock
        target.execute("PRAGMA journal_mode=DELETE")
        found = check_sqlite_copy(target, what)
        revision = sqlite_revision(target)
    finally:
        target.close()
    return found, revision


def check_destination(dest: Path, force: bool) -> None:
    """BackupError unless ``dest`` may be written (absent, or ``force``; its folder exists)."""
    if dest.is_dir():
        raise BackupError(f"{dest} is a folder: give the backup's file name")
    if dest.exists() and not force:
        raise BackupError(f"{dest} exists: choose a new name, or pass --force to replace it")
    if not dest.parent.is_dir():
        raise BackupError(f"the folder {dest.parent} does not exist")


def backup(url: str, dest: Path, *, force: bool = False) -> BackupReport:
    """Copy the database of ``url`` into the file ``dest`` while the server runs."""
    check_destination(dest, force)
    t0 = time.perf_counter()
    if is_sqlite(url):
        path = sqlite_path(url)
        if not path.is_file():
            raise BackupError(f"no database file {path} (DATABASE_URL {url})")
        if not is_sqlite_file(path):
            raise BackupError(f"{path} is not a SQLite database (DATABASE_URL {url})")
        if dest.exists() and dest.resolve() == path.resolve():
            raise BackupError(f"{dest} is the database itself: write the backup elsewhere")
        source = read_only(path)
        try:
            with staged(dest) as tmp:
                found, revision = copy_sqlite(source, tmp, "the copy")
                publish(tmp, dest)
        finally:
            source.close()
    else:
        found, revision = pg_dump(url, dest)
    return BackupReport(dest, dest.stat().st_size, time.perf_counter() - t0, found, revision)


def restore(src: Path, url: str, *, force: bool = False) -> BackupReport:
    """Bring the backup ``src`` back into the (empty) database of ``url``."""
    if not src.is_file():
        raise BackupError(f"no backup file {src}")
    with src.open("rb") as f:
        magic = f.read(len(SQLITE_MAGIC))
    t0 = time.perf_counter()
    if magic.startswith(PG_DUMP_MAGIC):
        if is_sqlite(url):
            raise BackupError(f"{src} is a PostgreSQL dump: DATABASE_URL must name PostgreSQL")
        found, revision = pg_restore(src, url, force)
        return BackupReport(None, src.stat().st_size, time.perf_counter() - t0, found, revision)
    if magic != SQLITE_MAGIC:
        raise BackupError(f"{src} is neither a SQLite backup nor a pg_dump archive")
    if not is_sqlite(url):
        raise BackupError(f"{src} is a SQLite backup: DATABASE_URL must name a SQLite file")
    target = sqlite_path(url)
    if target.exists() and target.resolve() == src.resolve():
        raise BackupError(f"{src} is the database of DATABASE_URL itself")
    refuse_non_empty_sqlite(target, force)
    target.parent.mkdir(parents=True, exist_ok=True)
    source = read_only(src)
    try:
        with staged(target) as tmp:
            found, revision = copy_sqlite(source, tmp, f"the backup {src}")
            for side in ("-wal", "-shm", "-journal"):  # never replayed into the new file
                with suppress(FileNotFoundError):
                    Path(f"{target}{side}").unlink()
            publish(tmp, target)
    finally:
        source.close()
    size = target.stat().st_size
    return BackupReport(target, size, time.perf_counter() - t0, found, revision)


def refuse_non_empty_sqlite(target: Path, force: bool) -> None:
    """BackupError if ``target`` holds anything (any study or participant, or is no database)
    and not ``force``: a restore never replaces data by accident."""
    if force or not target.exists() or target.stat().st_size == 0:
        return
    hint = "stop the server and move it away, or pass --force to replace it"
    if not is_sqlite_file(target):
        raise BackupError(f"{target} exists and is not a SQLite database: {hint}")
    conn = read_only(target)
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        held = counts(conn) if {"studies", "participants"} <= tables else {}
    finally:
        conn.close()
    if held.get("studies") or held.get("participants") or (tables and not held):
        what = ", ".join(f"{n} {k}" for k, n in held.items() if n) or "tables"
        raise BackupError(f"{target} is not empty ({what}): {hint}")


# --- PostgreSQL: pg_dump / pg_restore ------------------------------------------------------


def pg_tool(name: str) -> str:
    """The path of ``pg_dump`` or ``pg_restore``: on PATH, else the newest in
    /usr/lib/postgresql/*/bin; BackupError if there is none."""
    found = shutil.which(name)
    if found:
        return found
    candidates = glob.glob(f"/usr/lib/postgresql/*/bin/{name}")
    if not candidates:
        raise BackupError(
            f"{name} not found (on PATH or in /usr/lib/postgresql/*/bin): install PostgreSQL's "
            "client programs (Debian: postgresql-client) to back up a PostgreSQL database"
        )
    return max(candidates, key=lambda p: int(Path(p).parts[-3].split(".")[0]))


def libpq(url: str) -> tuple[str, dict[str, str]]:
    """The libpq connection URL of a SQLAlchemy ``url`` (password left out) and the
    environment that carries the password (PGPASSWORD: never on a command line)."""
    parsed = make_url(url)
    env = dict(os.environ)
    if parsed.password:
        env["PGPASSWORD"] = str(parsed.password)
    plain = parsed.set(drivername="postgresql", password=None)
    return plain.render_as_string(hide_password=False), env


def run_tool(command: list[str], env: dict[str, str], what: str) -> None:
    """Run a PostgreSQL client program; BackupError with its message if it fails."""
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        message = (done.stderr or done.stdout).strip().splitlines()[-5:]
        raise BackupError(f"{what} failed (exit {done.returncode}): {' / '.join(message)}")


@contextmanager
def pg_connection(url: str) -> Iterator[Connection]:
    """A connection to the PostgreSQL database of ``url``, or BackupError."""
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            yield conn
    except DBAPIError as exc:
        first = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise BackupError(f"PostgreSQL ({make_url(url).database}): {first}") from exc
    finally:
        engine.dispose()


def pg_revision(conn: Connection) -> str | None:
    """The Alembic revision stored in a PostgreSQL database (None before any migration)."""
    exists = conn.execute(text("SELECT to_regclass('alembic_version') IS NOT NULL")).scalar()
    return (
        conn.execute(text("SELECT version_num FROM alembic_version")).scalar() if exists else None
    )


def pg_dump(url: str, dest: Path) -> tuple[dict[str, int], str | None]:
    """Dump the database of ``url`` (custom format) into ``dest``; its counts and revision,
    read in the dump's own snapshot."""
    tool = pg_tool("pg_dump")
    conninfo, env = libpq(url)
    with pg_connection(url) as conn:
        conn = conn.execution_options(isolation_level="REPEATABLE READ")
        with conn.begin():  # the snapshot lives as long as this transaction
            snapshot = conn.execute(text("SELECT pg_export_snapshot()")).scalar_one()
            found, revision = counts(conn), pg_revision(conn)
            with staged(dest) as tmp:
                # zlib level 1: posterior blobs hardly compress; pg_dump's default level 6
                # took 4x as long for a dump 5 % smaller (docs/deployment.md, Backups)
                command = [tool, "--format=custom", "--compress=1", f"--snapshot={snapshot}"]
                command.append(f"--file={tmp}")
                run_tool([*command, "--dbname", conninfo], env, "pg_dump")
                run_tool([pg_tool("pg_restore"), "--list", str(tmp)], env, "reading the dump")
                publish(tmp, dest)
    return found, revision


def pg_restore(src: Path, url: str, force: bool) -> tuple[dict[str, int], str | None]:
    """Restore the dump ``src`` into the database of ``url`` (empty unless ``force``) in one
    transaction; its counts and revision afterwards."""
    tool = pg_tool("pg_restore")
    conninfo, env = libpq(url)
    with pg_connection(url) as conn:
        sql = (
            "SELECT count(*) FROM information_schema.tables"
            " WHERE table_schema NOT IN ('pg_catalog', 'information_schema')"
        )
        tables = conn.execute(text(sql)).scalar_one()
    if tables and not force:
        raise BackupError(
            f"the database {make_url(url).database} is not empty ({tables} tables): restore "
            "into a new database (createdb), or pass --force to replace its tables"
        )
    command = [tool, "--exit-on-error", "--single-transaction", "--no-owner", "--no-privileges"]
    if force:
        command += ["--clean", "--if-exists"]
    run_tool([*command, "--dbname", conninfo, str(src)], env, "pg_restore")
    with pg_connection(url) as conn:
        return counts(conn), pg_revision(conn)
