"""The exclusion list of a study: who is kept out of the analysis and the exports, and why.

An exclusion is one ``Exclusion`` row per participant (``rule`` = ``manual``, a check rule
such as ``attention_check`` / ``comprehension_check``, ``timed_out`` or a flag rule). Rules
create them automatically (``exclude_by_rule``, idempotent); a researcher adds one by hand
with a reason (``create``) and re-includes a participant by deleting it (``delete``).
``app.study.cohort`` is the one rule that reads them.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study.cohort import kind_of
from app.study.errors import BadInputError, ConflictError, NotFoundError
from app.study.models import Exclusion, Participant, Study
from app.study.session import recruitment

MAX_REASON = 2000
RULE_CREATOR = "rule"  # created_by of an automatic exclusion


def as_dict(row: Exclusion, participant: Participant | None = None) -> dict:
    """The JSON view of an exclusion (with the participant's external id and kind)."""
    return {
        "participant_id": row.participant_id,
        "external_id": participant.external_id if participant else None,
        "kind": kind_of(participant) if participant else None,
        "rule": row.rule,
        "reason": row.reason,
        "created_by": row.created_by,
        "created_at": row.created_at.isoformat() if row.created_at else None,
    }


def get(*, session: Session, participant_id: str) -> Exclusion | None:
    """The participant's exclusion, or None."""
    stmt = select(Exclusion).where(Exclusion.participant_id == participant_id)
    return session.scalars(stmt).one_or_none()


def list_exclusions(*, session: Session, study: Study) -> list[dict]:
    """Every exclusion of ``study``, oldest first, as JSON views."""
    stmt = (
        select(Exclusion, Participant)
        .join(Participant, Participant.id == Exclusion.participant_id)
        .where(Exclusion.study_id == study.id)
        .order_by(Exclusion.created_at, Exclusion.id)
    )
    return [as_dict(row, p) for row, p in session.execute(stmt)]


def _participant_of(*, session: Session, study: Study, participant_id: str) -> Participant:
    participant = session.get(Participant, participant_id)
    if participant is None or participant.study_id != study.id:
        raise NotFoundError(
            f"no participant {participant_id!r} in study {study.slug!r}", field="participant_id"
        )
    return participant


def create(
    *, session: Session, study: Study, participant_id: str, reason: str, created_by: str = "admin"
) -> dict:
    """Exclude a participant of ``study`` by hand (rule ``manual``) with a reason; 409 if
    they are already excluded. The result's ``recruitment`` says whether this reopened a
    recruitment place (``recruitment_effect``)."""
    reason = (reason or "").strip()
    if not reason:
        raise BadInputError("reason must be a non-empty text", field="reason")
    if len(reason) > MAX_REASON:
        raise BadInputError(f"reason must be at most {MAX_REASON} characters", field="reason")
    participant = _participant_of(session=session, study=study, participant_id=participant_id)
    existing = get(session=session, participant_id=participant.id)
    if existing is not None:
        raise ConflictError(
            f"participant {participant.id} is already excluded ({existing.rule}: "
            f"{existing.reason}); re-include them first",
            field="participant_id",
        )
    before = recruitment.admission(session=session, study=study)
    row = Exclusion(
        study_id=study.id,
        participant_id=participant.id,
        rule="manual",
        reason=reason,
        created_by=created_by,
    )
    session.add(row)
    session.flush()
    after = recruitment.admission(session=session, study=study)
    label = participant.external_id or participant.id
    effect = recruitment_effect(before=before.as_dict(), after=after.as_dict(), label=label)
    return {**as_dict(row, participant), "recruitment": effect}


def recruitment_effect(*, before: dict, after: dict, label: str) -> dict:
    """What an exclusion did to recruitment, from the admission views (``Admission.as_dict``)
    before and after it: only a real participant who completed or holds a place (active in
    the last 30 min) counts toward the target size and the quotas, so excluding one reopens
    a place when the study has a target size or a quota."""
    freed = (before["completed"] + before["active"]) - (after["completed"] + after["active"])
    limited = bool(after["target_size"]) or any(c["quota"] for c in after["conditions"])
    done = f"{after['completed']} completed"
    if after["target_size"]:
        done = f"{after['completed']} / {after['target_size']} completed"
    if freed > 0 and limited:
        message = (
            f"Excluded {label}. This reopens a recruitment place: they no longer count toward "
            f"the target ({done}, {after['active']} active), so one more participant can "
            "join; re-including them takes the place back."
        )
    elif freed > 0:
        message = (
            f"Excluded {label}. They no longer count as completed or active ({done}); the "
            "study has no target size or quota, so no place reopens."
        )
    else:
        message = (
            f"Excluded {label}. No recruitment place changes: only real participants who "
            "completed or are active hold one."
        )
    return {
        "reopens_place": freed > 0 and limited,
        "completed_before": before["completed"],
        "completed": after["completed"],
        "active": after["active"],
        "target_size": after["target_size"],
        "message": message,
    }


def delete(*, session: Session, study: Study, participant_id: str) -> None:
    """Re-include a participant of ``study``: delete their exclusion (404 if there is none)."""
    participant = _participant_of(session=session, study=study, participant_id=participant_id)
    row = get(session=session, participant_id=participant.id)
    if row is None:
        raise NotFoundError(f"participant {participant.id} is not excluded", field="participant_id")
    session.delete(row)
    session.flush()


def exclude_by_rule(*, session: Session, participant: Participant, rule: str, reason: str) -> bool:
    """Exclude ``participant`` by ``rule`` unless they are excluded already (by any rule or
    by hand, which is kept); return whether a row was added."""
    if get(session=session, participant_id=participant.id) is not None:
        return False
    session.add(
        Exclusion(
            study_id=participant.study_id,
            participant_id=participant.id,
            rule=rule,
            reason=reason,
            created_by=RULE_CREATOR,
        )
    )
    session.flush()
    return True
