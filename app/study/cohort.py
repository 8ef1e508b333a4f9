"""Who counts: the one rule for which participants the analysis, the exports and the counts see.

A participant is one of four kinds: ``real`` (recruited), ``pilot`` (through the pilot link:
stored, kept out unless asked for), ``simulated`` (a dry run) or ``preview`` (an admin walking
the study: never counted, never exported). Independently, a participant may be *excluded*: an
``Exclusion`` row (manual, or by a rule: a failed attention or comprehension check, a timed-out
session, a flag rule) keeps them out of the analysis and the exports unless asked for; the row
stores why. Everything that lists participants for results goes through ``cohort_filter``.

*Completed* has one meaning everywhere (dashboard, target line, analysis, exports, studies
list): finished (phase ``done``) and not excluded — ``is_completed`` / ``completed_clause``. A
finished participant who is excluded is counted apart, as "excluded", never as completed.

*Active* has one meaning too (``ACTIVE_WINDOW``): an unfinished participant seen in the last
30 minutes holds a place (admission, quotas); one not seen for longer has abandoned.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import ColumnElement, and_, exists, func, or_, select
from sqlalchemy.orm import Session

from app.study.errors import BadInputError
from app.study.models import Exclusion, Participant

KINDS = ("real", "pilot", "simulated", "preview")
ACTIVE_WINDOW = timedelta(minutes=30)  # seen within it: active; not seen for longer: abandoned


def kind_of(participant: Participant) -> str:
    """``preview``, ``simulated``, ``pilot`` or ``real`` (in that order of precedence)."""
    if participant.preview:
        return "preview"
    if participant.simulated:
        return "simulated"
    if participant.pilot:
        return "pilot"
    return "real"


@dataclass(frozen=True)
class Cohort:
    """Which participants a result is about: the kinds included and whether excluded ones are.

    The default is what a researcher's analysis means: real participants, exclusions respected.
    """

    kinds: tuple[str, ...] = ("real",)
    include_excluded: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.kinds) - set(KINDS)
        if unknown or not self.kinds:
            raise BadInputError(
                f"participant kinds must be among {', '.join(KINDS)}, not {sorted(unknown)}",
                field="kinds",
            )
        if "preview" in self.kinds:
            raise BadInputError("preview participants are never part of results", field="kinds")

    @classmethod
    def parse(
        cls, *, simulated: str = "false", pilot: str = "false", excluded: str = "false"
    ) -> Cohort:
        """The cohort of query parameters: ``simulated`` and ``pilot`` each ``false`` (left
        out, the default), ``true`` (only them) or ``all`` (with the real ones); ``excluded``
        ``false`` (respected, the default) or ``true`` (included)."""
        values = {"simulated": simulated, "pilot": pilot, "excluded": excluded}
        for name, value in values.items():
            allowed = ("true", "false") if name == "excluded" else ("true", "false", "all")
            if str(value).lower() not in allowed:
                raise BadInputError(
                    f"{name} must be {', '.join(allowed)}, not {str(value)[:50]!r}", field=name
                )
        sim, pil = simulated.lower(), pilot.lower()
        if sim == "true" and pil == "true":
            kinds: tuple[str, ...] = ("simulated", "pilot")
        elif sim == "true":
            kinds = ("simulated",)
        elif pil == "true":
            kinds = ("pilot",)
        else:
            kinds = ("real",) + ("simulated",) * (sim == "all") + ("pilot",) * (pil == "all")
        return cls(kinds=kinds, include_excluded=excluded.lower() == "true")


REAL = Cohort()


def kind_clause(kind: str) -> ColumnElement[bool]:
    """The SQL condition that a participant is of ``kind``."""
    p = Participant
    if kind == "preview":
        return p.preview.is_(True)
    if kind == "simulated":
        return and_(p.preview.is_(False), p.simulated.is_(True))
    if kind == "pilot":
        return and_(p.preview.is_(False), p.simulated.is_(False), p.pilot.is_(True))
    return and_(p.preview.is_(False), p.simulated.is_(False), p.pilot.is_(False))


def is_excluded_clause() -> ColumnElement[bool]:
    """The SQL condition that a participant has an exclusion."""
    return exists(select(Exclusion.id).where(Exclusion.participant_id == Participant.id))


def cohort_filter(cohort: Cohort = REAL) -> ColumnElement[bool]:
    """The SQL condition (on ``Participant``) of belonging to ``cohort``."""
    clause = or_(*(kind_clause(k) for k in cohort.kinds))
    if not cohort.include_excluded:
        clause = and_(clause, ~is_excluded_clause())
    return clause


def is_completed(participant: Participant, *, excluded: bool) -> bool:
    """Whether ``participant`` counts as completed: finished and not ``excluded``."""
    return participant.phase == "done" and not excluded


def completed_clause() -> ColumnElement[bool]:
    """The SQL condition that a participant counts as completed (finished, not excluded)."""
    return and_(Participant.phase == "done", ~is_excluded_clause())


def completion_counts(
    *, session: Session, study_id: int, kinds: tuple[str, ...] = ("real",)
) -> dict[str, int]:
    """``{"completed", "completed_excluded"}`` of the study's participants of ``kinds``: the
    completed ones (finished, not excluded) and the finished ones who are excluded."""
    of_kinds = and_(Participant.study_id == study_id, or_(*(kind_clause(k) for k in kinds)))

    def count(clause: ColumnElement[bool]) -> int:
        stmt = select(func.count(Participant.id)).where(of_kinds, clause)
        return int(session.scalar(stmt) or 0)

    finished_excluded = and_(Participant.phase == "done", is_excluded_clause())
    return {"completed": count(completed_clause()), "completed_excluded": count(finished_excluded)}
