"""When the database cannot store anything: a full disk, an I/O error, a read-only file.

``storage_failure(exc)`` names the cause of a failed SQLite write (``SQLITE_FULL``,
``SQLITE_IOERR``, ``SQLITE_READONLY``, ``SQLITE_CANTOPEN``), so that the web layer can answer
503 with a message that says so (not "busy": retrying in a second will not help until space is
back). ``startup_problem(url)`` is what ``rdyn serve`` checks before it starts: a data folder
that cannot be created or written, or a database file that cannot be written, is one line on
stderr and a non-zero exit instead of a server whose every write fails.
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


def startup_problem(url: str) -> str | None:
    """Why the SQLite database of ``url`` cannot be written, in one line, or None (also for
    other backends, which report their own errors per request).

    A missing data folder is created (as ``make_engine`` does); it is a problem only when it
    cannot be. The folder must be writable (SQLite creates its ``-wal`` and ``-shm`` files
    there), and an existing database file must open for writing and be a database.
    """
    path = sqlite_path(url)
    if path is None:
        return None
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"the data folder {folder} is missing and cannot be created: {_reason(exc)}"
    try:
        fd, probe = tempfile.mkstemp(prefix=".rdyn-write-check-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"the data folder {folder} is not writable: {_reason(exc)}"
    if not path.exists():
        return None
    if not path.is_file():
        return f"the database {path} is not a file"
    try:
        with path.open("r+b"):
            pass
    except OSError as exc:
        return f"the database file {path} is not writable: {_reason(exc)}"
    return _unreadable_database(path)


def _unreadable_database(path: Path) -> str | None:
    """Why SQLite cannot read ``path`` as a database (e.g. "file is not a database"), or None."""
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=rw", uri=True, timeout=20)
        try:
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        finally:
            conn.close()
    except sqlite3.Error as exc:
        return f"the database file {path} cannot be used: {exc}"
    return None


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)
