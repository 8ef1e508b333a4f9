"""Media files of imported query databases: ``GET /media/{checksum}/{path}`` (issue 30).

A ``rdyn-media/1`` clip's ``src``/``frames`` are URLs under ``/media/{database checksum}/``.
Only databases a study of this server uses are served (a study's ``query_db`` of the
imported world whose checksum is ``checksum``), and of those only the files the database lists
(its ``media``: the path, SHA-256 and size recorded at import), read from the database's media
folder: any other path, one that climbs out of the folder included, is 404, and so is a file
whose bytes no longer match its recorded SHA-256 (checked once per file version and process).
Range requests (206 with Content-Range; 416 outside the file) come from Starlette's
``FileResponse``. The server's CSP (``default-src 'self'``, ``img-src 'self' data:``) already
lets the page play them: nothing is loosened.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.imported.database import WORLD_NAME, ImportedDatabase
from app.imported.media_files import content_type, sha256
from app.study.errors import NotFoundError
from app.study.models import Study
from app.web.deps import SessionDep
from app.worlds.registry import database_world

router = APIRouter()
CHECKSUM = re.compile(r"[0-9a-f]{64}")
CACHE_CONTROL = "private, max-age=86400"
"""A database's media never change under one checksum (their hashes are in it)."""
NOT_FOUND = "no such media file"

_lock = threading.Lock()
_databases: dict[tuple[str, int, int], ImportedDatabase] = {}
_verified: dict[tuple[str, int, int], str] = {}
_known: dict[str, Path] = {}
"""checksum → the database file a study used it from: a hit reads no study row (on SQLite
every transaction takes the write lock, and an image sequence is many requests)."""


def _stat_key(path: Path) -> tuple[str, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return str(path), st.st_mtime_ns, st.st_size


def _load(path: Path) -> ImportedDatabase | None:
    """The imported database at ``path`` (cached per file version), or None."""
    key = _stat_key(path)
    if key is None:
        return None
    with _lock:
        if key in _databases:
            return _databases[key]
    try:
        if database_world(path) != WORLD_NAME:
            return None
        db = ImportedDatabase.load(path)
    except (ValueError, OSError):
        return None
    with _lock:
        _databases[key] = db
    return db


def study_database(session: Session, checksum: str) -> ImportedDatabase | None:
    """The imported database with ``checksum`` that a study of this server uses, or None."""
    with _lock:
        known = _known.get(checksum)
    db = None if known is None else _load(known)
    if db is not None and db.checksum == checksum:
        return db
    paths = []
    for config in session.scalars(select(Study.config)):
        if not isinstance(config, dict) or not isinstance(config.get("query_db"), str):
            continue
        if config.get("query_db_checksum") not in ("", None, checksum):
            continue
        paths.append(Path(config["query_db"]).resolve())
    for path in dict.fromkeys(paths):
        db = _load(path)
        if db is not None and db.checksum == checksum:
            with _lock:
                _known[checksum] = path
            return db
    return None


def _unchanged(path: Path, expected: str) -> bool:
    """Whether a media file's bytes still have the SHA-256 recorded at import."""
    key = _stat_key(path)
    if key is None:
        return False
    with _lock:
        known = _verified.get(key)
    if known is None:
        known = sha256(path)
        with _lock:
            _verified[key] = known
    return known == expected


@router.get("/media/{checksum}/{path:path}", include_in_schema=False)
def media_file(checksum: str, path: str, session: SessionDep) -> FileResponse:
    """Serve one media file of a study's imported database (module docstring)."""
    if not CHECKSUM.fullmatch(checksum):
        raise NotFoundError(NOT_FOUND)
    db = study_database(session, checksum)
    expected = None if db is None else db.media_files().get(path)
    folder = None if db is None else db.media_folder
    kind = content_type(path)
    if expected is None or folder is None or kind is None:
        raise NotFoundError(NOT_FOUND)
    file = (folder / path).resolve()
    if not file.is_relative_to(folder.resolve()) or not _unchanged(file, expected):
        raise NotFoundError(NOT_FOUND)
    return FileResponse(file, media_type=kind, headers={"cache-control": CACHE_CONTROL})
