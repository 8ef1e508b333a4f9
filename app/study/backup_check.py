"""Check a backup the way a lab should before trusting it (``rdyn backup --check``).

A SQLite backup file is opened read-only (``PRAGMA integrity_check``, foreign keys); a
PostgreSQL dump is checked once restored, through its database URL. Then, for every
participant: the rows keep the invariants every committed transaction keeps (answered
sub-queries a prefix of the shown ones, posterior snapshots 0..k with k at most the queries
answered, every sub-query of a stored selection), and the latest posterior snapshot is rebuilt
from the stored answers and the participant's seed (``posterior.recompute``) and compared with
the stored one bit for bit (samples, weights, sampler arrays and state).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session
from sqlalchemy.pool import NullPool

from app.study import backup as bk
from app.study.config import participant_config
from app.study.errors import StudyError
from app.study.learning import posterior as post
from app.study.learning import snapshots, steps
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, PosteriorSnapshot, QuerySelection, ShownSubquery


@dataclass
class CheckReport:
    """What a check found: counts, how many posteriors replayed, and every problem."""

    counts: dict[str, int]
    revision: str | None
    participants: int = 0
    replayed: int = 0
    without_posterior: int = 0  # joined, no posterior stored yet (before the first query)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the backup passed every check."""
        return not self.problems


def check(target: str, *, progress: Callable[[int, int], None] | None = None) -> CheckReport:
    """Check the backup ``target``: a SQLite file, or the URL of a (restored) database."""
    if bk.is_sqlite(target):
        target = str(bk.sqlite_path(target))
    if "://" in target:
        engine = create_engine(target, poolclass=NullPool)
        with bk.pg_connection(target) as conn:
            report = CheckReport(bk.counts(conn), bk.pg_revision(conn))
    else:
        path = Path(target)
        if not path.is_file():
            raise bk.BackupError(f"no backup file {path}")
        if not bk.is_sqlite_file(path):
            with path.open("rb") as f:
                if f.read(5) == bk.PG_DUMP_MAGIC:
                    raise bk.BackupError(
                        f"{path} is a pg_dump archive: restore it into a scratch database "
                        "(createdb; DATABASE_URL=... rdyn restore), then check that database: "
                        "rdyn backup --check postgresql+psycopg://.../scratch"
                    )
            raise bk.BackupError(f"{path} is not a SQLite database")
        conn = bk.read_only(path)
        try:
            report = CheckReport(bk.check_sqlite_copy(conn, str(path)), bk.sqlite_revision(conn))
        finally:
            conn.close()
        engine = bk.read_only_engine(path)
    try:
        if report.revision != bk.head_revision():
            report.problems.append(
                f"schema revision {report.revision}, this code's is {bk.head_revision()}: "
                "restore the backup, run `rdyn db upgrade` on it, then check that database"
            )
            return report
        with Session(engine) as session:
            check_participants(session, report, progress)
    finally:
        engine.dispose()
    return report


def check_participants(
    session: Session, report: CheckReport, progress: Callable[[int, int], None] | None
) -> None:
    """Check every participant's rows and replay their latest posterior (``report``)."""
    ids = list(session.scalars(select(Participant.id).order_by(Participant.created_at)))
    resources = LearningRuntime()
    try:
        for k, pid in enumerate(ids, 1):
            participant = session.get(Participant, pid)
            report.participants += 1
            report.problems += [f"participant {pid}: {p}" for p in invariants(session, pid)]
            try:
                problem = replay(session, participant, resources)
            except StudyError as exc:  # e.g. the study's query database is not on this machine
                problem = f"cannot replay: {exc.detail}"
            if problem is None:
                report.replayed += 1
            elif not problem:
                report.without_posterior += 1
            else:
                report.problems.append(f"participant {pid}: {problem}")
            session.expunge_all()  # snapshots are large: hold one participant's at a time
            if progress is not None:
                progress(k, len(ids))
    finally:
        resources.close()


def invariants(session: Session, pid: str) -> list[str]:
    """What is wrong with the participant's stored answers, selections and snapshots."""
    rows = session.scalars(
        select(ShownSubquery)
        .where(ShownSubquery.participant_id == pid)
        .order_by(ShownSubquery.query_index, ShownSubquery.subquery)
    ).all()
    chosen = dict(
        session.execute(
            select(QuerySelection.query_index, QuerySelection.db_query).where(
                QuerySelection.participant_id == pid
            )
        ).all()
    )
    iterations = list(
        session.scalars(
            select(PosteriorSnapshot.iteration)
            .where(PosteriorSnapshot.participant_id == pid)
            .order_by(PosteriorSnapshot.iteration)
        )
    )
    answered = [r for r in rows if r.choice is not None]
    problems = []
    if rows[: len(answered)] != answered or len(rows) - len(answered) > 1:
        problems.append("answered sub-queries are not a prefix of the shown ones")
    if any(chosen.get(r.query_index) != r.db_query for r in rows):
        problems.append("a sub-query without its query selection")
    if iterations != list(range(len(iterations))):
        problems.append(f"posterior snapshots {iterations} are not 0..k")
    complete = len({r.query_index for r in answered}) if answered else 0
    if len(iterations) > complete + 1:
        problems.append(f"{len(iterations)} posterior snapshots for {complete} answered queries")
    return problems


def replay(session: Session, participant: Participant, resources: LearningRuntime) -> str | None:
    """Rebuild the participant's latest posterior from their answers and seed: None if it
    equals the stored one bit for bit, "" if there is none yet, else what differs."""
    latest = session.scalars(
        select(PosteriorSnapshot)
        .where(PosteriorSnapshot.participant_id == participant.id)
        .order_by(PosteriorSnapshot.iteration.desc())
        .limit(1)
    ).one_or_none()
    if latest is None:
        return ""
    config = participant_config(participant)
    spec = config.model_spec()
    answered = steps.answered_queries(
        session=session, participant_id=participant.id, s=config.subqueries, seed=participant.seed
    )
    n = latest.iteration
    if len(answered) < n:
        return f"posterior {n} stored, but only {len(answered)} queries answered"
    prior = post.study_prior(spec, config.prior, config.prior_bound)
    db = resources.query_db(config)
    jumps = config.mode_jumps == "yes"
    smc, posterior = post.recompute(
        spec, db, participant.seed, config.samples, answered[:n], prior, mode_jumps=jumps
    )
    again = snapshots.encode(smc, posterior, n)
    differs = [
        name
        for name in ("samples", "weights", "state_arrays", "state")
        if getattr(latest, name) != getattr(again, name)
    ]
    return f"posterior {n} does not replay ({', '.join(differs)} differ)" if differs else None
