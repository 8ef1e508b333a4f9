"""When the database cannot store anything: a full disk, an I/O error, a read-only file.

``storage_failure(exc)`` names the cause of a failed SQLite write (``SQLITE_FULL``,
``SQLITE_IOERR``, ``SQLITE_READONLY``, ``SQLITE_CANTOPEN``), so that the web layer can answer
503 with a message that says so (not "busy": retrying in a second will not help until space is
back). ``startup_problem(url)`` is what ``rdyn serve`` checks before it starts: a missing or
read-only data folder, a missing, read-only or empty database file is one line on stderr and a
non-zero exit instead of a server whose every request fails.
"""

from __future__ import annotations

import os
import sqlite3
import tempfile
from pathlib import Path

from sqlalchemy import make_url

# SQLite's primary result codes (the low byte of the extended code) and what they mean here
STORAGE_CAUSES = {
    13: "the disk is full",  # SQLITE_FULL
    10: "a disk I/O error",  # SQLITE_IOERR (and its extended codes: _WRITE, _FSYNC, ...)
    8: "the database is read-only",  # SQLITE_READONLY
    14: "the database file cannot be opened",  # SQLITE_CANTOPEN
}


def storage_failure(exc: BaseException) -> str | None:
    """Why ``exc`` (a SQLAlchemy error or the driver's own) could not store data, in words
    (e.g. "the disk is full"); None when it is not a storage failure (e.g. a locked database)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        code = getattr(current, "sqlite_errorcode", None)
        if isinstance(current, sqlite3.Error) and isinstance(code, int):
            return STORAGE_CAUSES.get(code & 0xFF)
        current = getattr(current, "orig", None) or current.__cause__
    return None


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL (None for other backends and in-memory databases)."""
    if not url.startswith("sqlite"):
        return None
    database = make_url(url).database
    if database in (None, "", ":memory:") or database.startswith("file:"):
        return None
    return Path(database)


MIGRATE_FIRST = "run `rdyn db upgrade` (with this DATABASE_URL) first"


def startup_problem(url: str) -> str | None:
    """Why ``rdyn serve`` cannot serve the SQLite database of ``url``, in one line, or None
    (also for other backends, which report their own errors per request). Creates nothing.

    The data folder must exist and be writable (SQLite creates its ``-wal`` and ``-shm`` files
    there), and the database file must exist (a missing one: a wrong working directory or a
    lost folder, not a database to start empty), open for writing and hold tables.
    """
    path = sqlite_path(url)
    if path is None:
        return None
    folder = path.parent
    if not folder.is_dir():
        return f"the data folder {folder} does not exist (nor the database in it): {MIGRATE_FIRST}"
    try:
        fd, probe = tempfile.mkstemp(prefix=".rdyn-write-check-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"the data folder {folder} is not writable: {exc.strerror or exc}"
    if not path.exists():
        return f"the database file {path} does not exist: {MIGRATE_FIRST}"
    if not path.is_file():
        return f"the database {path} is not a file"
    try:
        with path.open("r+b"):
            pass
    except OSError as exc:
        return f"the database file {path} is not writable: {os_reason(exc, path)}"
    return _unusable_database(path)


def _unusable_database(path: Path) -> str | None:
    """Why SQLite cannot use ``path`` (e.g. "file is not a database", no tables), or None."""
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=rw", uri=True, timeout=20)
        try:
            (tables,) = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        finally:
            conn.close()
    except sqlite3.Error as exc:
        return f"the database file {path} cannot be used: {exc}"
    if not tables:
        return f"the database file {path} has no tables: {MIGRATE_FIRST}"
    return None


def os_reason(exc: OSError, about: Path | str | None = None) -> str:
    """The words of an ``OSError``, with the path it names when that is not ``about``."""
    reason = exc.strerror or str(exc)
    if exc.filename is not None and str(exc.filename) != str(about):
        reason += f" ({exc.filename})"
    return reason
