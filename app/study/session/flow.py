"""The participant state machine: consent → instructions → practice → learning → rating → done.

Every action checks the phase and the current step, records what the participant did and
moves the phase on; a resend of what is already recorded changes nothing, a contradicting one
raises ConflictError. Numerical follow-up work (posterior, selection, planning) is in ``learning``.
"""

from __future__ import annotations

import json

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.study import exclusions, faults, seeds
from app.study.config import StudyConfig
from app.study.errors import BadInputError, ConflictError, OutOfTurnError
from app.study.learning import finish, new_subquery
from app.study.models import (
    CheckAnswer,
    Participant,
    PracticeAnswer,
    Rating,
    RatingItem,
    ShownSubquery,
    utcnow,
)
from app.study.session import checks

MAX_EVENTS_BYTES = 64_000
ENDED = ("screened_out", "timed_out")  # sessions that ended early: no action changes them


def check_events(events: list | None) -> None:
    """Raise BadInputError if a trial's events are too large to store."""
    if events is not None and len(json.dumps(events)) > MAX_EVENTS_BYTES:
        raise BadInputError(
            f"events must serialise to at most {MAX_EVENTS_BYTES} bytes", field="events"
        )


def _phase_error(participant: Participant, action: str) -> OutOfTurnError:
    return OutOfTurnError(
        f"{action} is not possible now: the participant is in phase {participant.phase!r}"
    )


def consent(
    *,
    session: Session,
    participant: Participant,
    config: StudyConfig,  # noqa: ARG001 - every action takes the turn's configuration
    agree: bool,
) -> None:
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
    rng = seeds.participant_rng(participant.seed, seeds.PURPOSE_PRACTICE)
    return seeds.CHOICES[int(rng.integers(2))]


def screen_label(option: str, left: str) -> str:
    """Return the label on screen ("A" on the left, "B" on the right) of tree ``option``
    ("A" = node 2p+1) when tree option ``left`` was drawn on the left; "same" for the answer
    "about the same", which has no side."""
    if option == seeds.SAME:
        return "same"
    return "A" if option == left else "B"


def advance(
    *,
    session: Session,
    participant: Participant,
    config: StudyConfig,
    choice: str | None,
    rt_ms: int | None,
    events: list | None = None,
) -> None:
    """Leave the instructions (no choice) or the practice sub-query (with a choice and, from
    the page, the trial's events)."""
    check_events(events)
    phase = participant.phase
    if phase in ("consent", "declined", *ENDED):
        raise _phase_error(participant, "advancing")
    if phase == "instructions":
        if choice is not None:
            raise OutOfTurnError(
                "the practice question is not shown yet; send {} to leave instructions"
            )
        if config.comprehension_check == "on":
            raise OutOfTurnError(
                "answer the comprehension questions first (POST /participant/comprehension)"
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
        session.add(
            PracticeAnswer(
                participant_id=participant.id,
                db_query=config.practice_query,
                left=practice_left(participant),
                choice=choice,
                rt_ms=rt_ms if rt_ms is not None else 0,
                events=events,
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
    config: StudyConfig,
    query_index: int,
    subquery: int,
    choice: str,
    rt_ms: int,
    replays: int | None,
    events: list | None,
    clip_seconds: float | None = None,
) -> None:
    """Record the answer to the current sub-query and show the next one of the same query
    (after "about the same": of the option drawn from the participant's seed);
    ``clip_seconds``: how long the study's clips play (the flags' "too fast" rule)."""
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
    if config.attention_checks:
        done = answered_query_count(
            session=session, participant_id=participant.id, s=config.subqueries
        )
        due = checks.due_attention_index(
            session=session, participant=participant, config=config, done=done
        )
        if due is not None:
            raise OutOfTurnError(f"attention check {due} is due before the next sub-query")
    if choice == seeds.SAME and config.weak_answers != "on":
        raise BadInputError('this study offers no "about the same" answer: choose "A" or "B"')
    check_events(events)
    row.choice, row.rt_ms, row.replays, row.events = choice, rt_ms, replays, events
    row.answered_at = utcnow()
    if subquery < config.subqueries:
        option = seeds.continued_option(participant.seed, query_index, subquery, choice)
        chosen = row.node_a if option == "A" else row.node_b
        session.add(new_subquery(participant, query_index, subquery + 1, row.db_query, chosen))
    session.flush()
    refresh_flags(
        session=session, participant=participant, config=config, clip_seconds=clip_seconds
    )
    faults.point("answer:before_commit")


def rating_items(*, session: Session, participant_id: str) -> list[RatingItem]:
    """Return the participant's planned rating items in order."""
    stmt = select(RatingItem).where(RatingItem.participant_id == participant_id)
    return list(session.scalars(stmt.order_by(RatingItem.item_index)))


def rate(
    *,
    session: Session,
    participant: Participant,
    config: StudyConfig,
    item_index: int,
    ratings: dict[str, int],
    rt_ms: int,
    events: list | None = None,
    clip_seconds: float | None = None,
) -> None:
    """Record the ratings of the current rating item; finish the study after the last one
    (``clip_seconds``: as in :func:`answer`)."""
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
    check_events(events)
    item.events = events
    for clip_id, value in ratings.items():
        variant = item.variants[clip_id]["variant"]
        session.add(Rating(item_id=item.id, clip_id=clip_id, variant=variant, value=value))
    item.answered_at, item.rt_ms = utcnow(), rt_ms
    if item_index + 1 >= config.n_ratings:
        finish(participant, config)
    session.flush()
    refresh_flags(
        session=session, participant=participant, config=config, clip_seconds=clip_seconds
    )
    faults.point("rating:before_commit")


def answered_query_count(*, session: Session, participant_id: str, s: int) -> int:
    """Return how many hierarchical queries the participant has fully answered."""
    stmt = select(func.count(ShownSubquery.id)).where(
        ShownSubquery.participant_id == participant_id,
        ShownSubquery.subquery == s,
        ShownSubquery.choice.is_not(None),
    )
    return int(session.scalar(stmt) or 0)


# --- data quality: checks, screening out, flags (app.study.session.checks) ---------------


def screen_out(
    *, session: Session, participant: Participant, config: StudyConfig, kind: str, reason: str
) -> None:
    """Apply the failure rule of a check of ``kind`` (attention or comprehension):
    ``screen_out`` ends the session (phase ``screened_out``), ``flag`` lets it go on with a
    flag; either way the participant is excluded by the check's rule."""
    rule = checks.CHECK_RULES[kind]
    how = config.attention_fail if kind == "attention" else config.comprehension_fail
    if how == "screen_out":
        participant.phase = "screened_out"
        participant.finished_at = utcnow()
    else:
        checks.add_flag(participant, rule, reason)
    exclusions.exclude_by_rule(session=session, participant=participant, rule=rule, reason=reason)


def answer_check(
    *,
    session: Session,
    db: object,
    participant: Participant,
    config: StudyConfig,
    check_index: int,
    choice: str,
    rt_ms: int,
    events: list | None,
) -> None:
    """Record the answer to the due attention check (``db``: the study's query database, for
    the check's content); a wrong one applies ``attention_fail``."""
    stmt = select(CheckAnswer).where(
        CheckAnswer.participant_id == participant.id,
        CheckAnswer.kind == "attention",
        CheckAnswer.check_index == check_index,
    )
    row = session.scalars(stmt).one_or_none()
    if row is not None and row.answer is not None:
        if row.answer != choice:
            raise ConflictError(f"attention check {check_index} was answered {row.answer}")
        return
    if participant.phase != "learning":
        raise _phase_error(participant, "answering an attention check")
    done = answered_query_count(session=session, participant_id=participant.id, s=config.subqueries)
    due = checks.due_attention_index(
        session=session, participant=participant, config=config, done=done
    )
    if due != check_index:
        raise OutOfTurnError(
            f"attention check {check_index} is not the current one (current: {due})"
        )
    check_events(events)
    row = checks.shown_attention_check(
        session=session, db=db, participant=participant, config=config, index=check_index
    )
    row.answer, row.passed = choice, choice == row.expected
    row.rt_ms, row.events, row.answered_at = rt_ms, events, utcnow()
    if not row.passed:
        clicked, expected = (screen_label(o, row.shown["left"]) for o in (choice, row.expected))
        reason = (
            f"attention check {check_index + 1} (after {row.after_query} "
            f"quer{'y' if row.after_query == 1 else 'ies'}): clicked "
            f"{clicked} on screen, the car that drives onto the shoulder is {expected} on screen"
        )
        screen_out(
            session=session, participant=participant, config=config, kind="attention", reason=reason
        )
    session.flush()
    refresh_flags(session=session, participant=participant, config=config)


def comprehension_attempts(*, session: Session, participant_id: str) -> int:
    """How many attempts at the comprehension questions the participant has made."""
    rows = checks.answered_checks(
        session=session, participant_id=participant_id, kind="comprehension"
    )
    return len({r.shown.get("attempt") for r in rows})


def answer_comprehension(
    *,
    session: Session,
    participant: Participant,
    config: StudyConfig,
    attempt: int,
    answers: dict[str, str],
    rt_ms: int,
    events: list | None,
) -> None:
    """Record one attempt at the comprehension questions: all right → the practice; wrong →
    the instructions again (with hints) while attempts remain, else ``comprehension_fail``."""
    made = comprehension_attempts(session=session, participant_id=participant.id)
    if attempt < made:
        rows = checks.answered_checks(
            session=session, participant_id=participant.id, kind="comprehension"
        )
        given = {r.shown["question"]: r.answer for r in rows if r.shown.get("attempt") == attempt}
        if given != answers:
            raise ConflictError(f"comprehension attempt {attempt} was answered differently")
        return
    if participant.phase != "instructions" or config.comprehension_check != "on":
        raise _phase_error(participant, "answering the comprehension questions")
    if attempt != made:
        raise OutOfTurnError(f"comprehension attempt {attempt} is not the current one ({made})")
    checks.check_comprehension_answers(answers)
    check_events(events)
    shown = {q["id"]: q for q in checks.comprehension_questions(participant.seed, attempt)}
    wrong = []
    for i, q in enumerate(checks.COMPREHENSION):
        passed = answers[q.id] == q.correct
        wrong += [] if passed else [q.id]
        session.add(
            CheckAnswer(
                participant_id=participant.id,
                kind="comprehension",
                check_index=attempt * len(checks.COMPREHENSION) + i,
                shown={"attempt": attempt, "question": q.id, **shown[q.id]},
                expected=q.correct,
                answer=answers[q.id],
                passed=passed,
                rt_ms=rt_ms,
                events=events if i == 0 else None,  # one page: its events once
                answered_at=utcnow(),
            )
        )
    if not wrong:
        participant.phase = "practice"
    elif attempt + 1 >= config.comprehension_attempts:
        reason = f"comprehension check: {', '.join(wrong)} wrong in all {attempt + 1} attempts"
        screen_out(
            session=session,
            participant=participant,
            config=config,
            kind="comprehension",
            reason=reason,
        )
        if participant.phase == "instructions":  # flagged: the session goes on
            participant.phase = "practice"
    session.flush()


def refresh_flags(
    *,
    session: Session,
    participant: Participant,
    config: StudyConfig,
    clip_seconds: float | None = None,
) -> None:
    """Recompute the participant's suspicious-pattern flags (``checks.compute_flags``) from
    their answers and trial events; with ``flags_exclude`` = yes a new flag excludes them.
    ``clip_seconds``: how long the study's clips play at normal speed (None: driving's 5 s)."""
    stmt = select(ShownSubquery).where(ShownSubquery.participant_id == participant.id)
    answers = list(session.scalars(stmt))
    items = rating_items(session=session, participant_id=participant.id)
    check_trials = session.scalars(
        select(CheckAnswer.events).where(CheckAnswer.participant_id == participant.id)
    )
    trials = [a.events for a in answers] + [i.events for i in items] + list(check_trials)
    clip_ms = None if clip_seconds is None else clip_seconds * 1000.0
    raised = checks.compute_flags(
        answers=answers, trial_events=trials, config=config, clip_ms=clip_ms
    )
    fresh = checks.set_flags(participant, raised, rules=checks.FLAG_RULES)
    if config.flags_exclude == "yes":
        for flag in raised:
            if flag["flag"] in fresh:
                exclusions.exclude_by_rule(
                    session=session,
                    participant=participant,
                    rule=flag["flag"],
                    reason=flag["detail"],
                )
    session.flush()
