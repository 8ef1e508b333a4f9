"""Engines, sessions, migrations, fault points and the domain errors of the study layer.

SQLite engines: WAL, foreign keys, a busy timeout and ``BEGIN IMMEDIATE`` on every
transaction (a writer never deadlocks on an upgraded read lock); one pooled connection per
process. The participant lock key is stable across processes. Migrations step up and down one
revision at a time to the same schema. A fault point kills its process only when named.
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import IntegrityError

from app.study import errors, faults, migrate
from app.study.db import (
    SQLITE_BUSY_TIMEOUT_S,
    is_sqlite,
    make_engine,
    make_sessionmaker,
    participant_lock_key,
    transaction,
)
from app.study.models import Base, Participant, Study
from tests.sqlite_files import alembic_version as _version
from tests.sqlite_files import tables as _tables

ROOT = Path(__file__).resolve().parents[2]
REVISIONS = ["0001", "0002", "0003", "0004", "0005", "0006", "0007", "0008", "0009"]


# --- engines ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("sqlite:///data/x.sqlite3", True),
        ("sqlite://", True),
        ("sqlite+pysqlite:///x.db", True),
        ("postgresql+psycopg://u:p@localhost/db", False),
        ("mysql://localhost/db", False),
    ],
)
def test_is_sqlite_tells_the_backend_by_its_url(url: str, expected: bool) -> None:
    assert is_sqlite(url) is expected


def test_a_sqlite_engine_makes_its_folder_and_sets_its_pragmas(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "er" / "study.sqlite3"
    engine = make_engine(f"sqlite:///{path}")
    try:
        with engine.connect() as conn:
            pragma = {
                name: conn.exec_driver_sql(f"PRAGMA {name}").scalar()
                for name in ("journal_mode", "foreign_keys", "busy_timeout", "synchronous")
            }
        assert path.parent.is_dir() and path.exists()
        assert pragma == {
            "journal_mode": "wal",
            "foreign_keys": 1,
            "busy_timeout": SQLITE_BUSY_TIMEOUT_S * 1000,
            "synchronous": 1,  # NORMAL
        }
        assert engine.pool.size() == 1  # one connection: writers queue in the process
    finally:
        engine.dispose()


@pytest.mark.parametrize("url", ["sqlite://", "sqlite:///:memory:"])
def test_an_in_memory_engine_works_with_foreign_keys(url: str) -> None:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.execute(text("select 40 + 2")).scalar() == 42
    finally:
        engine.dispose()


def test_every_transaction_takes_the_write_lock_at_its_start(tmp_path: Path) -> None:
    """``BEGIN IMMEDIATE``: a transaction that has only read already excludes other writers,
    so two read-then-write transactions queue instead of deadlocking."""
    path = tmp_path / "lock.sqlite3"
    engine = make_engine(f"sqlite:///{path}")
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("create table t (x integer)")
        sessions = make_sessionmaker(engine)
        with sessions() as session:
            assert session.scalar(text("select count(*) from t")) == 0  # a read only
            other = sqlite3.connect(path, timeout=0, isolation_level=None)
            with pytest.raises(sqlite3.OperationalError, match="locked"):
                other.execute("BEGIN IMMEDIATE")
            session.commit()
            other.execute("BEGIN IMMEDIATE")  # free once the first committed
            other.execute("insert into t values (1)")
            other.execute("COMMIT")
            other.close()
            assert session.scalar(text("select count(*) from t")) == 1
    finally:
        engine.dispose()


def test_foreign_keys_are_enforced_on_the_migrated_schema(fresh_database, tmp_path: Path) -> None:  # noqa: ANN001
    url = fresh_database(tmp_path / "fk.sqlite3")
    engine = make_engine(url)
    try:
        sessions = make_sessionmaker(engine)
        with pytest.raises(IntegrityError), transaction(sessions) as session:
            session.add(Participant(study_id=9999, seed=1))
        with sessions() as session:
            assert session.scalars(select(Participant)).all() == []
    finally:
        engine.dispose()


def test_a_transaction_commits_on_success_and_rolls_back_on_error(fresh_database, tmp_path) -> None:  # noqa: ANN001
    engine = make_engine(fresh_database(tmp_path / "tx.sqlite3"))
    try:
        sessions = make_sessionmaker(engine)
        with transaction(sessions) as session:
            session.add(Study(slug="kept", name="Kept", config={}))
        with pytest.raises(RuntimeError), transaction(sessions) as session:
            session.add(Study(slug="dropped", name="Dropped", config={}))
            session.flush()  # written, then rolled back
            raise RuntimeError("a failure after the write")
        with sessions() as session:
            assert session.scalars(select(Study.slug)).all() == ["kept"]
    finally:
        engine.dispose()


def test_objects_stay_readable_after_their_session_committed(fresh_database, tmp_path) -> None:  # noqa: ANN001
    engine = make_engine(fresh_database(tmp_path / "ro.sqlite3"))
    try:
        with transaction(make_sessionmaker(engine)) as session:
            study = Study(slug="s", name="Readable", config={"n_queries": 3})
            session.add(study)
        assert study.name == "Readable" and study.config == {"n_queries": 3} and study.id > 0
    finally:
        engine.dispose()


# --- the participant lock key ----------------------------------------------------------------


@given(st.text(alphabet="0123456789abcdef-xyzü", min_size=1, max_size=60))
def test_lock_keys_are_signed_64_bit_and_deterministic(participant_id: str) -> None:
    key = participant_lock_key(participant_id)
    assert -(2**63) <= key < 2**63 and key == participant_lock_key(participant_id)


def test_lock_keys_differ_between_participants() -> None:
    ids = [f"participant-{i}" for i in range(2000)]
    assert len({participant_lock_key(i) for i in ids}) == len(ids)


def test_lock_keys_are_the_same_in_another_process() -> None:
    """Every uvicorn worker must compute the same key (no per-process hash seed)."""
    ids = ["a", "0b3c7d2e-0000-4000-8000-000000000000", "ü-ñ"]
    code = "import sys; from app.study.db import participant_lock_key as k; " + (
        "print([k(i) for i in sys.argv[1:]])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, *ids],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONHASHSEED": "12345", "PATH": "/usr/bin:/bin"},
    )
    assert out.stdout.strip() == str([participant_lock_key(i) for i in ids])


# --- migrations ------------------------------------------------------------------------------


def test_the_alembic_config_points_at_this_projects_migrations() -> None:
    cfg = migrate.alembic_config("sqlite:///somewhere.sqlite3")
    assert Path(cfg.get_main_option("script_location")) == ROOT / "migrations"
    assert cfg.attributes["url"] == "sqlite:///somewhere.sqlite3"
    versions = sorted(p.name[:4] for p in (ROOT / "migrations" / "versions").glob("0*.py"))
    assert versions == REVISIONS


def test_migrations_step_up_and_down_one_revision_at_a_time(tmp_path: Path) -> None:
    path = tmp_path / "steps.sqlite3"
    url = f"sqlite:///{path}"
    seen: dict[str, set[str]] = {}
    for revision in REVISIONS:
        migrate.upgrade(url, revision)
        assert _version(path) == revision
        seen[revision] = _tables(path)
    assert seen[REVISIONS[-1]] == set(Base.metadata.tables)
    assert all(seen[a] <= seen[b] for a, b in zip(REVISIONS, REVISIONS[1:], strict=False))
    for lower in reversed(REVISIONS[:-1]):
        migrate.downgrade(url, lower)
        assert _version(path) == lower and _tables(path) == seen[lower]
    migrate.downgrade(url)
    assert _tables(path) == set() and _version(path) is None


def test_upgrading_twice_changes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "twice.sqlite3"
    url = f"sqlite:///{path}"

    def upgraded_columns() -> dict[str, list[str]]:
        migrate.upgrade(url)
        engine = make_engine(url)
        try:
            with engine.connect() as conn:
                return {t: [c["name"] for c in inspect(conn).get_columns(t)] for t in _tables(path)}
        finally:
            engine.dispose()

    before = upgraded_columns()
    assert upgraded_columns() == before and _version(path) == REVISIONS[-1]


def test_an_unknown_revision_is_refused_and_the_database_is_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "bad.sqlite3"
    url = f"sqlite:///{path}"
    migrate.upgrade(url, "0002")
    before = _tables(path)
    with pytest.raises(Exception, match="9999"):
        migrate.upgrade(url, "9999")
    assert _tables(path) == before and _version(path) == "0002"


# --- fault points ----------------------------------------------------------------------------


def test_a_fault_point_is_inert_unless_named() -> None:
    assert faults.FAULT_POINT == ""  # the test run names none
    for name in ("answer:after_commit", "select:during", "anything"):
        faults.point(name)  # returns: this process is still here


def _run_points(env: dict[str, str], names: list[str]) -> subprocess.CompletedProcess:
    code = textwrap.dedent(
        """
        import sys
        from app.study import faults
        for name in sys.argv[1:]:
            print("reached", name, flush=True)
            faults.point(name)
        print("finished", flush=True)
        """
    )
    return subprocess.run(
        [sys.executable, "-c", code, *names],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin", **env},
        timeout=120,
    )


def test_a_named_fault_point_kills_the_process_on_its_nth_hit() -> None:
    names = ["a", "crash", "b", "crash", "crash", "c"]
    out = _run_points({"RDYN_FAULT_POINT": "crash", "RDYN_FAULT_AFTER": "2"}, names)
    assert out.returncode == -9  # SIGKILL: no clean-up, as a crash
    assert out.stdout.split("\n")[:-1] == [f"reached {n}" for n in names[:4]]
    once = _run_points({"RDYN_FAULT_POINT": "crash"}, ["a", "crash", "b"])
    assert once.returncode == -9 and once.stdout.split() == ["reached", "a", "reached", "crash"]
    other = _run_points({"RDYN_FAULT_POINT": "elsewhere"}, ["a", "crash"])
    assert other.returncode == 0 and other.stdout.strip().endswith("finished")


# --- domain errors ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cls", "status"),
    [
        (errors.StudyError, 400),
        (errors.NotFoundError, 404),
        (errors.ConflictError, 409),
        (errors.OutOfTurnError, 409),
        (errors.BadInputError, 422),
        (errors.UnauthorisedError, 401),
    ],
)
def test_each_domain_error_has_its_status_message_and_field(cls: type, status: int) -> None:
    error = cls("samples must be a multiple of 4", field="samples")
    assert isinstance(error, errors.StudyError) and isinstance(error, Exception)
    assert error.status == status and error.detail == str(error)
    assert error.field == "samples"
    assert cls("no field").field is None
