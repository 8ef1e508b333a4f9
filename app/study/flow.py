"""The participant state machine: consent → instructions → practice → learning → rating → done.

Every action checks the phase and the current step, records what the participant did and
moves the phase on; a resend of what is already recorded changes nothing, a contradicting one
raises ConflictError. Numerical follow-up work (posterior, selection, planning) is in ``learning``.
"""

from __future__ import annotations

import json

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.study import faults
from app.study.errors import BadInputError, ConflictError, OutOfTurnError
from app.study.learning import finish, new_subquery
from app.study.learning import posterior as post
from app.study.models import (
    Participant,
    PracticeAnswer,
    Rating,
    RatingItem,
    ShownSubquery,
    utcnow,
)
from app.study.studies import participant_config

MAX_EVENTS_BYTES = 64_000


def _phase_error(participant: Participant, action: str) -> OutOfTurnError:
    return OutOfTurnError(
        f"{action} is not possible now: the participant is in phase {participant.phase!r}"
    )


def consent(*, session: Session, participant: Participant, agree: bool) -> None:
    """Record consent (→ instructions) or its refusal (→ declined)."""
    if participant.phase == "consent":
        participant.phase = "instructions" if agree else "declined"
        participant.consented_at = utcnow() if agree else None
    elif participant.phase == "declined" and agree:
        raise ConflictError("consent was declined; the study has ended for this participant")
    elif participant.phase != "declined" and not agree:
        raise ConflictError("consent was already given")
    session.flush()


def practice_left(participant: Participant) -> str:
    """The side on which option A of the practice sub-query is drawn."""
    rng = post.participant_rng(participant.seed, post.PURPOSE_PRACTICE)
    return post.CHOICES[int(rng.integers(2))]


def advance(
    *, session: Session, participant: Participant, choice: str | None, rt_ms: int | None
) -> None:
    """Leave the instructions (no choice) or the practice sub-query (with a choice)."""
    phase = participant.phase
    if phase in ("consent", "declined"):
        raise _phase_error(participant, "advancing")
    if phase == "instructions":
        if choice is not None:
            raise OutOfTurnError(
                "the practice question is not shown yet; send {} to leave instructions"
            )
        participant.phase = "practice"
    elif choice is None and phase == "practice":
        raise BadInputError(
            'the practice question needs "choice" ("A" or "B") and "rt_ms"; '
            "an empty body only leaves the instructions"
        )
    elif choice is None:
        pass  # a resend of leaving the instructions, after the practice was answered
    elif phase == "practice":
        config = participant_config(participant)
        session.add(
            PracticeAnswer(
                participant_id=participant.id,
                db_query=config.practice_query,
                left=practice_left(participant),
                choice=choice,
                rt_ms=rt_ms if rt_ms is not None else 0,
            )
        )
        participant.phase = "learning"
    else:
        stmt = select(PracticeAnswer).where(PracticeAnswer.participant_id == participant.id)
        recorded = session.scalars(stmt).one_or_none()
        if recorded is None or recorded.choice != choice:
            raise ConflictError("the practice question was already answered differently")
    session.flush()


def current_subquery(*, session: Session, participant_id: str) -> ShownSubquery | None:
    """Return the first shown and unanswered sub-query, or None."""
    stmt = (
        select(ShownSubquery)
        .where(ShownSubquery.participant_id == participant_id, ShownSubquery.choice.is_(None))
        .order_by(ShownSubquery.query_index, ShownSubquery.subquery)
    )
    return session.scalars(stmt).first()


def answer(
    *,
    session: Session,
    participant: Participant,
    query_index: int,
    subquery: int,
    choice: str,
    rt_ms: int,
    replays: int | None,
    events: list | None,
) -> None:
    """Record the answer to the current sub-query and show the next one of the same query."""
    stmt = select(ShownSubquery).where(
        ShownSubquery.participant_id == participant.id,
        ShownSubquery.query_index == query_index,
        ShownSubquery.subquery == subquery,
    )
    row = session.scalars(stmt).one_or_none()
    if row is not None and row.choice is not None:
        if row.choice != choice:
            raise ConflictError(
                f"sub-query {subquery} of query {query_index} was answered {row.choice}"
            )
        return
    if participant.phase != "learning":
        raise _phase_error(participant, "answering a sub-query")
    current = current_subquery(session=session, participant_id=participant.id)
    if row is None or current is None or current.id != row.id:
        where = "none" if current is None else f"{current.query_index}/{current.subquery}"
        raise OutOfTurnError(
            f"sub-query {query_index}/{subquery} is not the current one (current: {where})"
        )
    if events is not None and len(json.dumps(events)) > MAX_EVENTS_BYTES:
        raise BadInputError(f"events must serialise to at most {MAX_EVENTS_BYTES} bytes")
    row.choice, row.rt_ms, row.replays, row.events = choice, rt_ms, replays, events
    row.answered_at = utcnow()
    if subquery < participant_config(participant).subqueries:
        chosen = row.node_a if choice == "A" else row.node_b
        session.add(new_subquery(participant, query_index, subquery + 1, row.db_query, chosen))
    session.flush()
    faults.point("answer:before_commit")


def rating_items(*, session: Session, participant_id: str) -> list[RatingItem]:
    """Return the participant's planned rating items in order."""
    stmt = select(RatingItem).where(RatingItem.participant_id == participant_id)
    return list(session.scalars(stmt.order_by(RatingItem.item_index)))


def rate(
    *,
    session: Session,
    participant: Participant,
    item_index: int,
    ratings: dict[str, int],
    rt_ms: int,
) -> None:
    """Record the ratings of the current rating item; finish the study after the last one."""
    items = {
        item.item_index: item
        for item in rating_items(session=session, participant_id=participant.id)
    }
    item = items.get(item_index)
    if item is not None and item.answered_at is not None:
        if {r.clip_id: r.value for r in item.ratings} != ratings:
            raise ConflictError(f"rating item {item_index} was already rated differently")
        return
    if participant.phase != "rating":
        raise _phase_error(participant, "rating")
    current = min((i for i, it in items.items() if it.answered_at is None), default=None)
    if item is None or current != item_index:
        raise OutOfTurnError(
            f"rating item {item_index} is not the current one (current: {current})"
        )
    ids = {clip["id"] for clip in item.clips}
    if set(ratings) != ids:
        raise BadInputError("rate every clip of the item exactly once, by its id")
    for clip_id, value in ratings.items():
        variant = item.variants[clip_id]["variant"]
        session.add(Rating(item_id=item.id, clip_id=clip_id, variant=variant, value=value))
    item.answered_at, item.rt_ms = utcnow(), rt_ms
    config = participant_config(participant)
    if item_index + 1 >= config.n_ratings:
        finish(participant, config)
    session.flush()
    faults.point("rating:before_commit")


def answered_query_count(*, session: Session, participant_id: str, s: int) -> int:
    """Return how many hierarchical queries the participant has fully answered."""
    stmt = select(func.count(ShownSubquery.id)).where(
        ShownSubquery.participant_id == participant_id,
        ShownSubquery.subquery == s,
        ShownSubquery.choice.is_not(None),
    )
    return int(session.scalar(stmt) or 0)
