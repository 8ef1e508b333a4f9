"""Engines, sessions and the cross-process participant lock, for SQLite and PostgreSQL.

SQLite: WAL mode, every transaction begun by ``BEGIN IMMEDIATE``. PostgreSQL (``postgresql+
psycopg://``): a checked connection pool, and ``participant_lock`` (a session-level advisory
lock) so that one participant's actions run one at a time across uvicorn workers.
"""

from __future__ import annotations

import hashlib
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, func, make_url, select
from sqlalchemy.orm import Session, sessionmaker

from app.study import faults

# Per worker process. A request holds at most one pooled connection at a time (plus one lock
# connection from the separate lock pool), and FastAPI runs sync routes on 40 threads.
PG_POOL = {"pool_size": 10, "max_overflow": 30, "pool_timeout": 30, "pool_recycle": 1800}
PG_LOCK_POOL = {"pool_size": 2, "max_overflow": 40, "pool_timeout": 30, "pool_recycle": 1800}
# SQLite: every transaction takes the file's write lock (BEGIN IMMEDIATE), so at most one runs
# at a time anyway. One pooled connection per process turns the wait for it into an immediate
# in-process hand-over (the pool's queue) instead of SQLite's busy handler, which polls with
# sleeps of up to 100 ms: under load the lock then sat idle between transactions and requests
# queued into timeouts. The busy timeout still covers other processes (CLI, several workers).
SQLITE_POOL = {"pool_size": 1, "max_overflow": 0, "pool_timeout": 20}
SQLITE_BUSY_TIMEOUT_S = 20

_lock_engines: weakref.WeakKeyDictionary[Engine, Engine] = weakref.WeakKeyDictionary()
_lock_engines_guard = threading.Lock()


def is_sqlite(url: str) -> bool:
    """Whether ``url`` names a SQLite database."""
    return url.startswith("sqlite")


def make_engine(url: str) -> Engine:
    """Create an engine for ``url``; on SQLite enable WAL, foreign keys and BEGIN IMMEDIATE.

    pysqlite's own transaction handling is switched off and every transaction starts with
    ``BEGIN IMMEDIATE`` (SQLAlchemy's "Serializable isolation / Savepoints" recipe), so two
    writers never deadlock on a read lock upgraded to a write lock: the second one waits.
    Other backends (PostgreSQL) get a pool that checks connections before handing them out,
    so a restarted database server costs one failed check, not a failed request.
    """
    if not is_sqlite(url):
        return create_engine(url, pool_pre_ping=True, **PG_POOL)
    path = url.split(":///", 1)[-1]
    if path and path != ":memory:":
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    if make_url(url).database in (None, "", ":memory:"):
        engine = create_engine(url, connect_args={"check_same_thread": False})
    else:
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_S},
            **SQLITE_POOL,
        )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:  # noqa: ANN001
        dbapi_connection.isolation_level = None  # we emit BEGIN ourselves
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_S * 1000}")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection) -> None:  # noqa: ANN001
        full = faults.disk_full_pragma()  # None unless a disk-full test asks for it
        if full is not None:
            connection.exec_driver_sql(full)
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """A session factory whose objects stay readable after commit."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One session and transaction for scripts: commit on success, roll back on error."""
    with factory() as session, session.begin():
        yield session


def participant_lock_key(participant_id: str) -> int:
    """The signed 64-bit advisory-lock key of a participant (stable across processes)."""
    digest = hashlib.sha256(b"rdyn-participant:" + participant_id.encode()).digest()
    return int.from_bytes(digest[:8], "big", signed=True)


def _lock_engine(engine: Engine) -> Engine:
    """A second pool on ``engine``'s database for lock connections, disposed with it.

    Locks come from their own pool so that a thread holding a lock and waiting for a session
    connection can never starve the threads that hold session connections (no pool deadlock).
    """
    with _lock_engines_guard:
        lock_engine = _lock_engines.get(engine)
        if lock_engine is None:
            lock_engine = create_engine(engine.url, pool_pre_ping=True, **PG_LOCK_POOL)
            _lock_engines[engine] = lock_engine
            event.listen(engine, "engine_disposed", lambda _engine: lock_engine.dispose())
        return lock_engine


@contextmanager
def participant_lock(session: Session, participant_id: str) -> Iterator[None]:
    """Hold the participant's database-wide lock for the block (all processes, all workers).

    PostgreSQL: ``pg_advisory_lock`` on a connection of its own, so it outlives the commits
    inside the block (the action's, then the posterior work's) and is released even if the
    block fails (``pg_advisory_unlock``; a dropped connection releases it too). SQLite needs
    nothing: every transaction begins with ``BEGIN IMMEDIATE``, which serialises writers of
    the file across processes. Take it after the per-process ``ParticipantLocks`` lock, so
    threads of one process queue there and hold at most one lock connection per participant.
    """
    engine = session.get_bind()
    if engine.dialect.name != "postgresql":
        yield
        return
    key = participant_lock_key(participant_id)
    with _lock_engine(engine).connect() as conn:
        conn.execute(select(func.pg_advisory_lock(key)))
        conn.commit()  # keep no transaction open while the block runs
        try:
            yield
        finally:
            conn.execute(select(func.pg_advisory_unlock(key)))
            conn.commit()
