"""Participant identity: create or resume from a study link, tokens, authentication.

Who may join: an open study takes real newcomers until it is full (``recruitment``); a pilot
(the pilot link's key) may join a draft, open or paused study; an admin's preview
(``start_preview``) any study but a closed one. Everyone already in a study may resume it
while it is not closed; after it closed, those who finished still see their code.
"""

from __future__ import annotations

import hashlib
import secrets
from datetime import timedelta

from sqlalchemy import delete, select
from sqlalchemy.orm import Session, joinedload

from app.study import seeds
from app.study.config import CLOSED_TEXT, PAUSED_TEXT, config_of
from app.study.errors import (
    BadInputError,
    ConflictError,
    NotFoundError,
    StudyError,
    UnauthorisedError,
)
from app.study.models import (
    CheckAnswer,
    Exclusion,
    Participant,
    ParticipantEvidence,
    ParticipantToken,
    PosteriorSnapshot,
    PracticeAnswer,
    QuerySelection,
    Rating,
    RatingItem,
    ShownSubquery,
    Study,
    utcnow,
)
from app.study.session import conditions, recruitment

EXTERNAL_ID_KEYS = ("PROLIFIC_PID", "workerId")
PAUSED_MESSAGE = PAUSED_TEXT  # the defaults of the study's paused_text and closed_text
CLOSED_MESSAGE = CLOSED_TEXT


class StudyPausedError(StudyError):
    """A new participant arrived while the study is paused (those already in continue)."""

    status = 403

    def __init__(self, message: str = PAUSED_MESSAGE) -> None:
        super().__init__(message)


FINISHED_PHASES = ("done", "screened_out")
"""Phases whose page holds a code for the recruiter: shown even after the study closed."""


class StudyClosedError(StudyError):
    """The study has closed: nobody joins or resumes through the study link (but those who
    finished still see their completion or screen-out code)."""

    status = 410

    def __init__(self, message: str = CLOSED_MESSAGE) -> None:
        super().__init__(message)


def not_found(study: Study) -> NotFoundError:
    """The error of a study participants may not know of (a draft)."""
    return NotFoundError(f"no study {study.slug!r}")


def cookie_participant(
    *, session: Session, study: Study, cookie_token: str | None
) -> Participant | None:
    """The participant of ``study`` holding the study's cookie, or None."""
    known = get_by_token(session=session, token=cookie_token) if cookie_token else None
    return known if known is not None and known.study_id == study.id else None


def by_external_id(
    *, session: Session, study: Study, external_id: str | None
) -> Participant | None:
    """The participant of ``study`` with the recruiter id ``external_id``, or None."""
    external_id = (external_id or "").strip() or None
    if external_id is None:
        return None
    stmt = select(Participant).where(
        Participant.study_id == study.id, Participant.external_id == external_id
    )
    return session.scalars(stmt).one_or_none()


def check_newcomer(*, session: Session, study: Study, pilot: bool = False) -> None:
    """Raise unless a newcomer may join ``study`` now (a pilot: unless closed or a draft
    without the key; a real one: open and not full), with the study's participant text."""
    config = config_of(study)
    if study.status == "closed":
        raise StudyClosedError(config.closed_text)
    if pilot:
        return
    if study.status == "draft":
        raise not_found(study)
    if study.status != "open":
        raise StudyPausedError(config.paused_text)
    recruitment.check_admission(session=session, study=study)


def check_page_open(
    *, session: Session, study: Study, cookie_token: str | None, pilot: bool = False
) -> Participant | None:
    """Raise unless the study page may be shown to this visitor; return the cookie's
    participant of the study, if any.

    Closed: StudyClosedError for everyone but a participant who finished (``FINISHED_PHASES``:
    their page shows their code). Otherwise one of the study's participants (by the study's
    cookie) sees it; a newcomer as ``check_newcomer`` says (paused: StudyPausedError; full:
    StudyFullError; a draft: not found, unless ``pilot``).
    """
    known = cookie_participant(session=session, study=study, cookie_token=cookie_token)
    if study.status == "closed":
        if known is not None and known.phase in FINISHED_PHASES:
            return known
        raise StudyClosedError(config_of(study).closed_text)
    if known is None:
        check_newcomer(session=session, study=study, pilot=pilot)
    return known


def hash_token(token: str) -> str:
    """The SHA-256 hex digest under which a token is stored."""
    return hashlib.sha256(token.encode()).hexdigest()


def issue_token(*, session: Session, participant: Participant) -> str:
    """Create a new bearer token for ``participant`` and return it (only its hash is stored)."""
    token = secrets.token_urlsafe(32)
    session.add(ParticipantToken(participant_id=participant.id, token_hash=hash_token(token)))
    return token


def get_by_token(*, session: Session, token: str) -> Participant | None:
    """Return the participant holding ``token``, or None."""
    stmt = (
        select(Participant)
        .join(ParticipantToken, ParticipantToken.participant_id == Participant.id)
        .where(ParticipantToken.token_hash == hash_token(token))
        .options(joinedload(Participant.study))  # every request reads its study next
    )
    return session.scalars(stmt).one_or_none()


def create_or_resume(
    *,
    session: Session,
    study: Study,
    external_id: str | None,
    params: dict,
    user_agent: str | None,
    cookie_token: str | None,
    simulated: bool = False,
    pilot: bool = False,
) -> tuple[Participant, str, bool]:
    """Return (participant, token, created): resume by external id or cookie, else create.

    Only an open study that is not full takes new real participants; a pilot (``pilot``: the
    caller checked the pilot key) may also join a draft or paused one; a paused study resumes
    those already in it (StudyPausedError for anyone else); a draft resumes only its pilot and
    preview participants; a closed one refuses everyone (StudyClosedError) but those who
    finished (``FINISHED_PHASES``), who resume to their code. Sessions past the time limit are
    marked timed out first (``recruitment.mark_timed_out``).
    """
    external_id = (external_id or "").strip() or None
    from_cookie = cookie_participant(session=session, study=study, cookie_token=cookie_token)
    existing = None
    if external_id is not None:
        existing = by_external_id(session=session, study=study, external_id=external_id)
    elif from_cookie is not None:
        existing = from_cookie
    if study.status == "closed":
        if existing is None or existing.phase not in FINISHED_PHASES:
            raise StudyClosedError(config_of(study).closed_text)
    else:
        recruitment.mark_timed_out(session=session, study=study)
    if (
        existing is not None
        and study.status == "draft"
        and not (existing.pilot or existing.preview)
    ):
        existing = None  # a draft knows only its pilots and previews
        if not pilot:
            raise not_found(study)
    if existing is not None:
        existing.last_seen_at = utcnow()
        same = from_cookie is not None and from_cookie.id == existing.id
        token = cookie_token if same else issue_token(session=session, participant=existing)
        session.flush()
        return existing, token, False
    check_newcomer(
        session=session, study=study, pilot=pilot or simulated and study.status == "open"
    )
    participant = new_participant(
        session=session,
        study=study,
        external_id=external_id,
        params=params,
        user_agent=user_agent,
        simulated=simulated,
        pilot=pilot,
    )
    token = issue_token(session=session, participant=participant)
    session.flush()
    return participant, token, True


def new_participant(
    *,
    session: Session,
    study: Study,
    external_id: str | None = None,
    params: dict | None = None,
    user_agent: str | None = None,
    simulated: bool = False,
    pilot: bool = False,
    preview: bool = False,
    condition: str | None = None,
) -> Participant:
    """Add a participant (in ``condition``, else one assigned among those of their kind)."""
    seed = secrets.randbits(62)
    rng = seeds.participant_rng(seed, seeds.PURPOSE_CONDITION)
    kind = "preview" if preview else "simulated" if simulated else "pilot" if pilot else "real"
    if condition is None:
        condition = conditions.assign(session=session, study=study, rng=rng, kind=kind)
    participant = Participant(
        study_id=study.id,
        external_id=external_id,
        params=params or {},
        user_agent=(user_agent or "")[:500] or None,
        phase="consent",
        seed=seed,
        config_version=study.config_version,
        simulated=simulated,
        pilot=pilot,
        preview=preview,
        condition=condition,
        step_started_at=utcnow(),
    )
    session.add(participant)
    session.flush()
    return participant


def authenticate(*, session: Session, tokens: list[str]) -> Participant:
    """Return the one participant matching the presented tokens or raise UnauthorisedError."""
    found = {p.id: p for t in tokens if t and (p := get_by_token(session=session, token=t))}
    if not found:
        raise UnauthorisedError("missing or unknown participant token")
    if len(found) > 1:
        raise UnauthorisedError("several participant tokens; send one as 'Authorization: Bearer'")
    participant = next(iter(found.values()))
    now = utcnow()
    seen = participant.last_seen_at
    if seen is None or (now - seen).total_seconds() >= LAST_SEEN_RESOLUTION_S:
        participant.last_seen_at = now  # at most one write per participant per resolution
    return participant


LAST_SEEN_RESOLUTION_S = 10.0
"""``last_seen_at`` is rewritten when it is at least this old, so a participant's reads do
not each write their row (monitoring's windows are minutes; polls come every 1-5 s)."""


PREVIEW_KEPT = timedelta(hours=24)
PREVIEW_OWNER = "preview_of"  # the params key naming the admin session that made a preview


def start_preview(
    *, session: Session, study: Study, owner: str, condition: str | None = None
) -> tuple[Participant, str]:
    """Create an admin's preview participant of ``study`` (draft, open or paused) and its
    token; delete the same admin session's earlier previews of the study and every preview
    older than a day. ``condition``: the condition to walk (default: assigned as usual)."""
    if study.status == "closed":
        raise ConflictError(f"a closed study cannot be previewed; {study.slug!r} is closed")
    names = [c["name"] for c in config_of(study).conditions]
    if condition is not None and condition not in names:
        allowed = ", ".join(names) or "none: the study has no conditions"
        raise BadInputError(
            f"unknown condition {condition!r} (conditions: {allowed})", field="condition"
        )
    owner_digest = hash_token(owner)[:16]
    stale = select(Participant).where(Participant.preview.is_(True))
    cutoff = utcnow() - PREVIEW_KEPT
    for old in list(session.scalars(stale)):
        mine = old.study_id == study.id and (old.params or {}).get(PREVIEW_OWNER) == owner_digest
        if mine or old.created_at < cutoff:
            delete_participant(session=session, participant_id=old.id)
    participant = new_participant(
        session=session,
        study=study,
        params={PREVIEW_OWNER: owner_digest},
        preview=True,
        condition=condition,
    )
    token = issue_token(session=session, participant=participant)
    session.flush()
    return participant, token


def get_participant_or_raise(*, session: Session, participant_id: str) -> Participant:
    """Return the participant with ``participant_id`` or raise NotFoundError."""
    participant = session.get(Participant, participant_id)
    if participant is None:
        raise NotFoundError(f"no participant {participant_id!r}")
    return participant


def delete_participant(*, session: Session, participant_id: str) -> dict[str, int]:
    """Delete every row of a participant (GDPR erasure); return the rows deleted per table."""
    participant = get_participant_or_raise(session=session, participant_id=participant_id)
    item_ids = select(RatingItem.id).where(RatingItem.participant_id == participant.id)
    deleted = {"ratings": _delete(session, delete(Rating).where(Rating.item_id.in_(item_ids)))}
    for model in (
        Exclusion,
        CheckAnswer,
        ParticipantEvidence,
        RatingItem,
        PosteriorSnapshot,
        ShownSubquery,
        QuerySelection,
        PracticeAnswer,
        ParticipantToken,
    ):
        stmt = delete(model).where(model.participant_id == participant.id)
        deleted[model.__tablename__] = _delete(session, stmt)
    session.delete(participant)
    session.flush()
    deleted["participants"] = 1
    return deleted


def _delete(session: Session, stmt) -> int:  # noqa: ANN001
    return int(session.execute(stmt).rowcount or 0)
