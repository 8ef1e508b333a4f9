"""Participant identity: create or resume from a study link, tokens, authentication."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study import conditions
from app.study.errors import StudyError, UnauthorisedError
from app.study.learning import posterior as post
from app.study.models import Participant, ParticipantToken, Study, utcnow

EXTERNAL_ID_KEYS = ("PROLIFIC_PID", "workerId")
PAUSED_MESSAGE = (
    "This study is paused and is not taking new participants right now. Please come back later."
)
CLOSED_MESSAGE = (
    "This study has closed. Please return it on the site you came from (e.g. Prolific), "
    "or contact the researchers."
)


class StudyPausedError(StudyError):
    """A new participant arrived while the study is paused (those already in continue)."""

    status = 403

    def __init__(self) -> None:
        super().__init__(PAUSED_MESSAGE)


class StudyClosedError(StudyError):
    """The study has closed: nobody joins or resumes through the study link."""

    status = 410

    def __init__(self) -> None:
        super().__init__(CLOSED_MESSAGE)


def check_page_open(*, session: Session, study: Study, cookie_token: str | None) -> None:
    """Raise unless the study page may be shown: open, or paused to one of its participants
    (by the study's cookie); StudyClosedError for a closed study."""
    if study.status == "closed":
        raise StudyClosedError()
    if study.status == "paused":
        known = get_by_token(session=session, token=cookie_token) if cookie_token else None
        if known is None or known.study_id != study.id:
            raise StudyPausedError()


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
) -> tuple[Participant, str, bool]:
    """Return (participant, token, created): resume by external id or cookie, else create.

    Only an open study takes new participants; a paused one resumes those already in it
    (StudyPausedError for anyone else); a closed one refuses everyone (StudyClosedError).
    """
    if study.status == "closed":
        raise StudyClosedError()
    external_id = (external_id or "").strip() or None
    from_cookie = get_by_token(session=session, token=cookie_token) if cookie_token else None
    if from_cookie is not None and from_cookie.study_id != study.id:
        from_cookie = None
    existing = None
    if external_id is not None:
        stmt = select(Participant).where(
            Participant.study_id == study.id, Participant.external_id == external_id
        )
        existing = session.scalars(stmt).one_or_none()
    elif from_cookie is not None:
        existing = from_cookie
    if existing is not None:
        existing.last_seen_at = utcnow()
        same = from_cookie is not None and from_cookie.id == existing.id
        token = cookie_token if same else issue_token(session=session, participant=existing)
        session.flush()
        return existing, token, False
    if study.status != "open":
        raise StudyPausedError()
    seed = secrets.randbits(62)
    rng = post.participant_rng(seed, post.PURPOSE_CONDITION)
    participant = Participant(
        study_id=study.id,
        external_id=external_id,
        params=params,
        user_agent=(user_agent or "")[:500] or None,
        phase="consent",
        seed=seed,
        config_version=study.config_version,
        simulated=simulated,
        condition=conditions.assign(session=session, study=study, rng=rng, simulated=simulated),
    )
    session.add(participant)
    session.flush()
    token = issue_token(session=session, participant=participant)
    session.flush()
    return participant, token, True


def authenticate(*, session: Session, tokens: list[str]) -> Participant:
    """Return the one participant matching the presented tokens or raise UnauthorisedError."""
    found = {p.id: p for t in tokens if t and (p := get_by_token(session=session, token=t))}
    if not found:
        raise UnauthorisedError("missing or unknown participant token")
    if len(found) > 1:
        raise UnauthorisedError("several participant tokens; send one as 'Authorization: Bearer'")
    participant = next(iter(found.values()))
    participant.last_seen_at = utcnow()
    return participant
