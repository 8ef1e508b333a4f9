"""Between-subject conditions: balanced random assignment of new participants.

A condition (``StudyConfig.conditions``) may override the acquisition, the number of queries,
the sample count and its quota. A new participant goes to one of the conditions with the
fewest *counted* participants of their kind, chosen at random among ties: those who completed
the study and those still active (seen in the last 30 minutes). Arrivals who abandoned,
declined, were screened out or timed out do not count, so a condition that loses people early
is refilled. Real participants are counted as ``app.study.cohort`` says (excluded ones do not
count); pilot and preview participants never count toward the real balance or the quotas. A
real newcomer is never assigned to a condition whose quota (``quota``, 0 = none) is reached.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime

import numpy as np
from sqlalchemy import case, func, or_, select
from sqlalchemy.orm import Session

from app.study.cohort import ACTIVE_WINDOW, REAL, cohort_filter, kind_clause
from app.study.models import Participant, Study, utcnow

# phases after which a participant is no longer taking the study
ENDED_PHASES = ("done", "declined", "screened_out", "timed_out")


def _kind_filter(kind: str):  # noqa: ANN202 - a SQL clause
    return cohort_filter(REAL) if kind == "real" else kind_clause(kind)


def occupancy(
    *, session: Session, study: Study, kind: str = "real", now: datetime | None = None
) -> dict[str | None, dict[str, int]]:
    """``{condition: {"completed", "active"}}`` of the participants of ``kind`` in ``study``
    (condition None: a study without conditions); active = not ended, seen in the last 30 min."""
    since = (now or utcnow()) - ACTIVE_WINDOW
    done = Participant.phase == "done"
    active = Participant.phase.not_in(ENDED_PHASES) & (Participant.last_seen_at >= since)
    stmt = (
        select(
            Participant.condition,
            func.sum(case((done, 1), else_=0)),
            func.sum(case((active, 1), else_=0)),
        )
        .where(Participant.study_id == study.id, _kind_filter(kind), or_(done, active))
        .group_by(Participant.condition)
    )
    return {
        name: {"completed": int(n_done or 0), "active": int(n_active or 0)}
        for name, n_done, n_active in session.execute(stmt)
    }


def counted_per_condition(
    *, session: Session, study: Study, simulated: bool = False, kind: str | None = None
) -> dict[str, int]:
    """Completed plus recently active participants of each condition, of ``kind`` (default:
    ``simulated`` or ``real``)."""
    names = [c["name"] for c in study.config.get("conditions") or []]
    found = occupancy(session=session, study=study, kind=kind or _kind(simulated))
    return {name: sum(found.get(name, {}).values()) for name in names}


def _kind(simulated: bool) -> str:
    return "simulated" if simulated else "real"


def quotas(study: Study) -> dict[str, int]:
    """Each condition's quota (its own, else the study's ``quota``; 0 = none)."""
    default = int(study.config.get("quota") or 0)
    return {
        c["name"]: int(c.get("quota", default) or 0) for c in study.config.get("conditions") or []
    }


def open_conditions(counts: dict[str, int], limits: dict[str, int]) -> dict[str, int]:
    """The conditions (with their counts) whose quota is not reached."""
    return {name: n for name, n in counts.items() if not limits.get(name) or n < limits[name]}


def least_filled(counts: dict[str, int], rng: np.random.Generator) -> str:
    """A condition with the smallest count, uniformly at random among ties."""
    low = min(counts.values())
    tied: Sequence[str] = [name for name, n in counts.items() if n == low]
    return tied[int(rng.integers(len(tied)))]


def assign(
    *,
    session: Session,
    study: Study,
    rng: np.random.Generator,
    simulated: bool = False,
    kind: str | None = None,
) -> str | None:
    """The condition of a new participant of ``study`` (None when it has no conditions).

    Balanced among the participants of the newcomer's kind; a real newcomer only among the
    conditions below their quota (``recruitment.check_admission`` refuses them when none is).
    """
    if not study.config.get("conditions"):
        return None
    kind = kind or _kind(simulated)
    counts = counted_per_condition(session=session, study=study, kind=kind)
    if kind == "real":
        counts = open_conditions(counts, quotas(study)) or counts
    return least_filled(counts, rng)
