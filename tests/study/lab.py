"""A study on a fresh migrated database whose participants are driven by the learning steps
alone (``pending_work`` → ``compute`` → ``apply``) and the ORM, for the study-level tests of
``app.study.learning`` (``test_steps.py``, ``test_turn_locks.py``); ``settle`` is
``Turn.settle`` itself."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.study import studies
from app.study.config import participant_config
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.learning import Result, apply, compute, new_subquery, pending_work, runtime
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant, RatingItem, ShownSubquery, utcnow
from app.study.session.turn import Turn, prepare_rating_item
from tests.web.conftest import create_open_study

M = 40  # posterior samples of the lab's studies


@dataclass
class CountedTurn(Turn):
    """The production turn, counting the results it stores."""

    applied: int = 0

    def apply(self, result: Result) -> None:
        """Store ``result`` (``Turn.apply``) and count it."""
        super().apply(result)
        self.applied += 1


class Lab:
    """One study on a fresh migrated database, its participants driven by the steps."""

    def __init__(self, sessions: sessionmaker[Session], resources: LearningRuntime) -> None:
        self.sessions = sessions
        self.resources = resources

    def join(self, slug: str = "steps", *, seed: int = 4242, phase: str = "learning") -> str:
        """A participant who has just reached ``phase`` (as the flow leaves them)."""
        with transaction(self.sessions) as session:
            study = studies.get(session=session, slug=slug)
            participant = Participant(study_id=study.id, seed=seed, phase=phase)
            session.add(participant)
            session.flush()
            return participant.id

    def pending(self, pid: str):  # noqa: ANN201
        """The participant's pending work, read in a session of its own."""
        with self.sessions() as session:
            return pending_work(session=session, participant=session.get_one(Participant, pid))

    def step(self, pid: str, *, ahead: bool = False) -> Result | None:
        """One pending → compute → apply round; None when nothing was pending."""
        with self.sessions() as session:
            participant = session.get_one(Participant, pid)
            work = pending_work(session=session, participant=participant, ahead=ahead)
            session.commit()
            if work is None:
                return None
            result = compute(work=work, resources=self.resources)
            apply(session=session, participant=participant, result=result)
            session.commit()
            return result

    def settle(self, pid: str) -> int:
        """``Turn.settle``: rounds until nothing is pending; how many results it stored."""
        with self.sessions() as session:
            turn = CountedTurn.of(session, session.get_one(Participant, pid), self.resources)
            turn.settle()
            return turn.applied

    def answer(self, pid: str, choice: str = "A") -> ShownSubquery:
        """Answer the participant's open sub-query as the flow does (the next one shown)."""
        with transaction(self.sessions) as session:
            participant = session.get_one(Participant, pid)
            row = session.scalars(
                select(ShownSubquery)
                .where(ShownSubquery.participant_id == pid, ShownSubquery.choice.is_(None))
                .order_by(ShownSubquery.query_index, ShownSubquery.subquery)
            ).first()
            assert row is not None, "no sub-query is open"
            row.choice, row.answered_at, row.rt_ms = choice, utcnow(), 100
            config = participant_config(participant)
            if row.subquery < config.subqueries:
                chosen = row.node_a if choice == "A" else row.node_b
                session.add(
                    new_subquery(
                        participant, row.query_index, row.subquery + 1, row.db_query, chosen
                    )
                )
            session.flush()
            session.expunge(row)
            return row

    def to_rating(self, pid: str) -> None:
        """Through a one-query study: settled, the query answered "AB", settled again (learning
        done, item 0 planned)."""
        self.settle(pid)
        self.answer_query(pid, "AB")
        self.settle(pid)

    def first_answered(self) -> str:
        """A new participant whose first query is answered "AB" (not yet settled)."""
        pid = self.join()
        self.settle(pid)
        self.answer_query(pid, "AB")
        return pid

    def rating_participant(self) -> str:
        """A new participant taken through the one-query study to its first rating item."""
        pid = self.join()
        self.to_rating(pid)
        return pid

    def only_item(self, session, pid: str):  # noqa: ANN001, ANN201
        """The participant's one stored rating item."""
        return session.scalars(select(RatingItem).where(RatingItem.participant_id == pid)).one()

    def prepare(self, pid: str, hold: runtime.Hold | None = None) -> bool | None:
        """``turn.prepare_rating_item`` for the participant, under ``hold`` (default: a lock
        of the lab's own)."""
        return prepare_rating_item(
            sessions=self.sessions,
            resources=self.resources,
            hold=hold or runtime.ParticipantLocks().hold,
            participant_id=pid,
        )

    def answer_query(self, pid: str, choices: str = "AB") -> None:
        for choice in choices:
            self.answer(pid, choice)

    def count(self, model: type, pid: str) -> int:
        with self.sessions() as session:
            stmt = select(func.count()).select_from(model).where(model.participant_id == pid)
            return int(session.scalar(stmt))

    def participant(self, pid: str) -> Participant:
        with self.sessions() as session:
            return session.get_one(Participant, pid)

    def rate_all(self, pid: str) -> None:
        """Mark every stored rating item answered (what the ratings route records)."""
        with transaction(self.sessions) as session:
            for item in session.scalars(select(RatingItem).where(RatingItem.participant_id == pid)):
                item.answered_at = item.answered_at or utcnow()


@pytest.fixture(name="make_lab")
def make_lab_fixture(
    tmp_path: Path, query_db_path: Path, fresh_database: Callable[..., str]
) -> Iterator[Callable[..., Lab]]:
    """``make_lab(**config)``: a fresh database with the open study ``steps``."""
    engines, made = [], []

    def build(**config: object) -> Lab:
        url = fresh_database(tmp_path / f"steps{len(engines)}.sqlite3")
        engine = make_engine(url)
        engines.append(engine)
        sessions = make_sessionmaker(engine)
        cfg = dict(
            query_db=str(query_db_path), samples=M, n_queries=2, n_ratings=1, planner_restarts=1
        )
        with transaction(sessions) as session:
            create_open_study(session=session, slug="steps", name="Steps", config={**cfg, **config})
        lab = Lab(sessions, LearningRuntime())
        made.append(lab)
        return lab

    yield build
    for lab in made:
        lab.resources.close()
    for engine in engines:
        engine.dispose()
