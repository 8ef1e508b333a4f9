"""The schema is made by the Alembic migration and matches the models."""

from __future__ import annotations

import sqlite3

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine

from app.study import migrate
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.learning.evidence import EvidenceRow
from app.study.models import Base, Participant, ParticipantEvidence, Study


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


def test_0004_drops_is_open_and_its_downgrade_restores_it_from_the_status(tmp_path):
    path = tmp_path / "status.sqlite3"
    url = f"sqlite:///{path}"
    migrate.upgrade(url, "0003")
    with sqlite3.connect(path) as conn:
        for i, (status, is_open) in enumerate([("open", 1), ("paused", 0), ("draft", 0)]):
            conn.execute(
                "insert into studies (slug, name, is_open, status, config, config_version,"
                " created_at) values (?, ?, ?, ?, '{}', 1, '2026-01-01')",
                (f"s{i}", f"S{i}", is_open, status),
            )
    migrate.upgrade(url)
    with sqlite3.connect(path) as conn:
        columns = {row[1] for row in conn.execute("pragma table_info(studies)")}
        assert "is_open" not in columns and "status" in columns
        assert conn.execute("select count(*) from studies").fetchone()[0] == 3
    migrate.downgrade(url, "0003")
    with sqlite3.connect(path) as conn:
        rows = conn.execute("select status, is_open from studies order by id").fetchall()
    assert rows == [("open", 1), ("paused", 0), ("draft", 0)]


def test_0008_adds_the_evidence_table_and_its_downgrade_drops_only_it(tmp_path):
    path = tmp_path / "evidence.sqlite3"
    url = f"sqlite:///{path}"
    migrate.upgrade(url, "0007")
    assert "participant_evidence" not in tables(path)
    migrate.upgrade(url)
    engine = make_engine(url)
    with transaction(make_sessionmaker(engine)) as session:
        study = Study(slug="s", name="S", config={})
        session.add(study)
        session.flush()
        participant = Participant(study_id=study.id, seed=1, phase="done")
        session.add(participant)
        session.flush()
        row = EvidenceRow(3, -4.0, -5.0, -4.5, "replay", 200, 0.1)
        session.add(ParticipantEvidence(participant_id=participant.id, **row.columns()))
    engine.dispose()
    with sqlite3.connect(path) as conn:
        assert conn.execute("select log_evidence from participant_evidence").fetchall() == [(-4.0,)]
    migrate.downgrade(url, "0007")
    assert "participant_evidence" not in tables(path)
    with sqlite3.connect(path) as conn:
        assert conn.execute("select count(*) from participants").fetchone()[0] == 1
    migrate.upgrade(url)
    with sqlite3.connect(path) as conn:
        assert conn.execute("select count(*) from participant_evidence").fetchone()[0] == 0
