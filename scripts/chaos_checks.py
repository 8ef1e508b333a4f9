"""The database checks of scripts/chaos.py: every acknowledged write stored exactly once, every
participant finished, posteriors that replay bit for bit, no advisory lock left held.

Each check returns a list of violations (empty: it holds) and a few figures for the summary.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from app.study.config import config_of
from app.study.db import make_engine, make_sessionmaker, participant_lock_key
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.learning.runtime import LearningRuntime
from app.study.learning.steps import answered_queries
from app.study.models import (
    Exclusion,
    Participant,
    PosteriorSnapshot,
    Rating,
    RatingItem,
    ShownSubquery,
    Study,
)


@dataclass
class Ledger:
    """Every write a server acknowledged (a 2xx answer reached the participant)."""

    joins: dict = field(default_factory=dict)  # external id -> participant id
    answers: dict = field(default_factory=dict)  # (participant id, query, subquery) -> choice
    ratings: dict = field(default_factory=dict)  # (participant id, item) -> {clip id: value}
    exclusions: dict = field(default_factory=dict)  # participant id -> reason (admin writes)


def check_database(url: str, slug: str, ledger: Ledger) -> tuple[list[str], dict[str, int]]:
    """All checks of the stored study ``slug`` against ``ledger``: (violations, figures)."""
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            study = session.scalar(select(Study).where(Study.slug == slug))
            if study is None:
                return [f"no study {slug!r} in the database"], {}
            violations: list[str] = []
            figures: dict[str, int] = {}
            for check in (check_joins, check_answers, check_ratings, check_exclusions):
                v, f = check(session, study, ledger)
                violations += v
                figures.update(f)
            v, f = check_replay(session, study)
            violations += v
            figures.update(f)
        if engine.dialect.name == "postgresql":
            v, f = check_advisory_locks(engine, list(ledger.joins.values()))
            violations += v
            figures.update(f)
    finally:
        engine.dispose()
    return violations, figures


def _participants(session: Session, study: Study) -> list[Participant]:
    return list(session.scalars(select(Participant).where(Participant.study_id == study.id)))


def check_joins(session: Session, study: Study, ledger: Ledger) -> tuple[list[str], dict]:
    """One participant per acknowledged join (the acknowledged id), and each one finished."""
    rows = _participants(session, study)
    by_external = Counter(p.external_id for p in rows)
    ids = {p.external_id: p.id for p in rows}
    out = []
    for external, pid in ledger.joins.items():
        if by_external[external] != 1 or ids.get(external) != pid:
            out.append(f"join {external}: {by_external[external]} participants stored")
    unfinished = [p for p in rows if p.phase != "done"]
    out += [f"participant {p.external_id} stuck in phase {p.phase!r}" for p in unfinished]
    return out, {"joins acknowledged": len(ledger.joins), "participants stored": len(rows)}


def check_answers(session: Session, study: Study, ledger: Ledger) -> tuple[list[str], dict]:
    """Each acknowledged answer stored exactly once, with its choice."""
    rows = session.execute(
        select(
            ShownSubquery.participant_id,
            ShownSubquery.query_index,
            ShownSubquery.subquery,
            ShownSubquery.choice,
        )
        .join(Participant, Participant.id == ShownSubquery.participant_id)
        .where(Participant.study_id == study.id, ShownSubquery.choice.is_not(None))
    ).all()
    stored = Counter((r[0], r[1], r[2]) for r in rows)
    choice = {(r[0], r[1], r[2]): r[3] for r in rows}
    out = [f"answer {k} stored {stored[k]} times" for k in ledger.answers if stored[k] != 1]
    out += [
        f"answer {k}: stored {choice[k]!r}, acknowledged {c!r}"
        for k, c in ledger.answers.items()
        if stored[k] == 1 and choice[k] != c
    ]
    out += [f"answer {k} stored {n} times" for k, n in stored.items() if n > 1]
    return out, {"answers acknowledged": len(ledger.answers), "answers stored": len(rows)}


def check_ratings(session: Session, study: Study, ledger: Ledger) -> tuple[list[str], dict]:
    """Each acknowledged rating item's ratings stored exactly once, with their values."""
    rows = session.execute(
        select(RatingItem.participant_id, RatingItem.item_index, Rating.clip_id, Rating.value)
        .join(Rating, Rating.item_id == RatingItem.id)
        .join(Participant, Participant.id == RatingItem.participant_id)
        .where(Participant.study_id == study.id)
    ).all()
    per_clip = Counter((r[0], r[1], r[2]) for r in rows)
    stored: dict[tuple, dict] = {}
    for pid, item, clip, value in rows:
        stored.setdefault((pid, item), {})[clip] = value
    out = [f"rating {k} of clip {c} stored {n} times" for (*k, c), n in per_clip.items() if n > 1]
    out += [
        f"ratings of item {k}: stored {stored.get(k)}, acknowledged {v}"
        for k, v in ledger.ratings.items()
        if stored.get(k) != v
    ]
    return out, {"rating items acknowledged": len(ledger.ratings), "ratings stored": len(rows)}


def check_exclusions(session: Session, study: Study, ledger: Ledger) -> tuple[list[str], dict]:
    """Each acknowledged admin exclusion stored once, with its reason."""
    rows = session.execute(
        select(Exclusion.participant_id, Exclusion.reason).where(Exclusion.study_id == study.id)
    ).all()
    count = Counter(r[0] for r in rows)
    reason = dict(rows)
    out = [
        f"exclusion of {pid}: stored {count[pid]} times, reason {reason.get(pid)!r}"
        for pid, why in ledger.exclusions.items()
        if count[pid] != 1 or reason[pid] != why
    ]
    return out, {
        "admin writes acknowledged": len(ledger.exclusions),
        "exclusions stored": len(rows),
    }


def check_replay(session: Session, study: Study) -> tuple[list[str], dict]:
    """Every stored posterior snapshot equals the one rebuilt from the stored answers and the
    participant's seed (``posterior.recompute``), bit for bit."""
    config = config_of(study)
    spec = config.model_spec()
    runtime = LearningRuntime()
    try:
        db = runtime.query_db(config)
    finally:
        runtime.close()
    prior = post.study_prior(spec, config.prior, config.prior_bound)
    jumps = config.mode_jumps == "yes"
    out, replayed = [], 0
    for p in _participants(session, study):
        answered = answered_queries(
            session=session, participant_id=p.id, s=config.subqueries, seed=p.seed
        )
        stored = session.scalars(
            select(PosteriorSnapshot)
            .where(PosteriorSnapshot.participant_id == p.id)
            .order_by(PosteriorSnapshot.iteration)
        ).all()
        if [s.iteration for s in stored] != list(range(len(stored))):
            out.append(f"participant {p.external_id}: snapshots {[s.iteration for s in stored]}")
        for snap in stored:
            n = snap.iteration
            smc, result = post.recompute(
                spec, db, p.seed, config.samples, answered[:n], prior, mode_jumps=jumps
            )
            again = snapshots.encode(smc, result, n)
            same = (snap.samples, snap.weights, snap.state_arrays) == (
                again.samples,
                again.weights,
                again.state_arrays,
            )
            if not same:
                out.append(f"participant {p.external_id}: posterior {n} does not replay")
            replayed += 1
    return out, {"posteriors replayed": replayed}


def check_advisory_locks(engine, participant_ids: list[str]) -> tuple[list[str], dict]:  # noqa: ANN001
    """No advisory lock is held once everyone is done, and every participant's lock can be
    taken at once from a new connection (none is held by a dead server's backend)."""
    out = []
    with engine.connect() as conn:
        held = conn.execute(
            text("SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND granted")
        ).scalar_one()
        if held:
            out.append(f"{held} advisory locks still held after the loop")
        blocked = 0
        for pid in participant_ids:
            key = participant_lock_key(pid)
            if not conn.execute(select(func.pg_try_advisory_lock(key))).scalar_one():
                blocked += 1
            else:
                conn.execute(select(func.pg_advisory_unlock(key)))
        conn.commit()
        if blocked:
            out.append(f"{blocked} participants' advisory locks are held by someone")
    return out, {
        "advisory locks held after the loop": int(held),
        "locks taken": len(participant_ids),
    }
